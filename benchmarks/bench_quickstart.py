"""What the README's quick start costs, step by step, on this machine (issue 24 point 1).

    python benchmarks/bench_quickstart.py [--num-frames 60] [--size 240 320] [--write]

The quick start's commands, read from the README (so the benchmark runs what the README says), on a synthetic
clip made into an MP4, each as a user runs it: a fresh ``maskattn`` process, start-up and model build included.
Weights cannot be downloaded here, so each ``--checkpoint FILE`` becomes ``--random-init``: the same
architecture at the same input size (SAM2 at its config's 1024, DA3 at 504), so the same arithmetic — the times
are a real run's, the map is meaningless. Where ffmpeg is missing the frames are decoded by OpenCV (timed the
same way). ``--write`` puts the table into benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QUICK = "## Quick start: your video → a static map"
START, END = "<!-- quickstart:start -->", "<!-- quickstart:end -->"


def quick_start() -> list[list[str]]:
    """The README quick start's commands (continuation lines joined, comments dropped)."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text[text.index(QUICK):], re.S).group(1)
    joined = re.sub(r"\\\n\s*", " ", block)
    return [shlex.split(ln) for ln in joined.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _maskattn(args, cwd) -> None:
    subprocess.run([sys.executable, "-m", "maskattn.cli", *args], cwd=cwd, check=True, stdout=subprocess.DEVNULL)


def run(num_frames: int, size: tuple[int, int]) -> dict:
    from maskattn.testing.prompts import prompts_from_truth
    from maskattn.testing.video import extract_frames, write_mp4

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cwd = Path(tmp)
        _maskattn(["synth", "--out", "clip", "--num-frames", str(num_frames), "--size", *map(str, size)], cwd)
        cmds = quick_start()
        video = next(c[c.index("-i") + 1] for c in cmds if c[0] == "ffmpeg")
        write_mp4(cwd / "clip" / "frames", cwd / video)
        for cmd in cmds[1:]:
            t = time.perf_counter()
            if cmd[0] == "mkdir":
                for folder in cmd[2:]:
                    (cwd / folder).mkdir(parents=True, exist_ok=True)
            elif cmd[0] == "ffmpeg":
                extract_frames(cmd, cwd)
            else:
                args = list(cmd[1:])
                if "--checkpoint" in args:
                    i = args.index("--checkpoint")
                    args[i:i + 2] = ["--random-init"]
                if args[0] == "segment":
                    prompts = cwd / args[args.index("--prompts") + 1]
                    prompts.write_text(json.dumps(prompts_from_truth(cwd / "clip")))
                    t = time.perf_counter()
                _maskattn(args, cwd)
            rows.append({"step": cmd[1] if cmd[0] == "maskattn" else cmd[0],
                         "command": shlex.join(cmd)[:80], "seconds": time.perf_counter() - t,
                         "load": os.getloadavg()[0]})
    total = sum(r["seconds"] for r in rows)
    return {"machine": machine(), "num_frames": num_frames, "size": list(size),
            "ffmpeg": bool(shutil.which("ffmpeg")), "rows": rows, "total_s": total}


def table(res: dict) -> str:
    m = res["machine"]
    H, W = res["size"]
    extract = "ffmpeg" if res["ffmpeg"] else "OpenCV (no ffmpeg here)"
    lines = [f"Machine: {m['machine']}, {m['cpus']} CPU threads, Python {m['python']}, torch {m['torch']}; run "
             f"{m['date']}. The README's quick start on a {res['num_frames']}-frame {H}×{W} MP4, `--random-init` for "
             f"each `--checkpoint`, frames decoded by {extract}.", "",
             "| step | command | seconds | 1-min load after |", "|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['step']} | `{r['command']}` | {r['seconds']:.1f} | {r['load']:.1f} |")
    lines.append(f"| all | | {res['total_s']:.1f} | |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-frames", type=int, default=60)
    ap.add_argument("--size", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    ap.add_argument("--write", action="store_true", help="put the table into benchmarks/README.md")
    a = ap.parse_args()
    res = run(a.num_frames, tuple(a.size))
    print(table(res))
    if a.write:
        write_result("quickstart", res, START, END, table(res), "### The README's quick start, step by step (`bench_quickstart.py`)\n\n")


if __name__ == "__main__":
    main()
