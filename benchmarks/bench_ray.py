"""The Ray executor beside the sequential run (issue 15): same outputs, wall time of each.

    python benchmarks/bench_ray.py        # 120 frames at 96×128 through the stand-in network, 2 local workers

Both runs are `maskattn reconstruct --model standin --variant cumulative --stitch dense --chunk 24
--overlap 12` on one synthetic clip, each in a fresh child process (the Ray run includes starting its
local instance with 2 CPUs and sending the weights once). "Same outputs": every chunk file's tensors and
metadata, the fused cloud and the trajectory are compared. Writes ``results.json["ray"]`` and the Ray table
in README.md between its own markers, so it can run alone; ``run_all.py`` runs it with the rest.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from common import put_block  # noqa: E402

START, END = "<!-- ray:start -->", "<!-- ray:end -->"
_CLI = "import sys; from maskattn.cli import main; sys.exit(main(sys.argv[1:]))"


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _cli(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", _CLI, *args], check=True, env=_env(), stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def _same(a: Path, b: Path) -> bool:
    import numpy as np
    from safetensors import safe_open

    for pa in sorted((a / "chunks").glob("*.safetensors")):
        with safe_open(str(pa), "np") as fa, safe_open(str(b / "chunks" / pa.name), "np") as fb:
            if fa.metadata() != fb.metadata() or sorted(fa.keys()) != sorted(fb.keys()):
                return False
            if not all(np.array_equal(fa.get_tensor(k), fb.get_tensor(k)) for k in fa.keys()):
                return False
    return all((a / n).read_bytes() == (b / n).read_bytes() for n in ("fused.ply", "trajectory.txt"))


def run(frames: int = 120, size=(96, 128)) -> dict:
    work = Path(tempfile.mkdtemp(prefix="maskattn-bench-ray-"))
    synth = work / "synth"
    _cli(["synth", "--out", str(synth), "--num-frames", str(frames), "--size", *map(str, size), "--motion", "walk"])
    _cli(["prior", "--instances", str(synth / "instances"), "--hands", "hand", "--onsets", str(synth / "onsets.json"),
          "--out", str(synth / "prior")])
    common = ["reconstruct", "--frames", str(synth / "frames"), "--masks", str(synth / "prior" / "cumulative"),
              "--model", "standin", "--chunk", "24", "--overlap", "12"]
    seq = _cli(common + ["--out", str(work / "sequential")])
    ray = _cli(common + ["--out", str(work / "ray"), "--executor", "ray"])
    summary = json.loads((work / "ray" / "summary.json").read_text())
    return {"frames": frames, "size": list(size), "chunks": summary["num_chunks"],
            "workers": summary["executor"]["cluster"].get("CPU"), "sequential_s": seq, "ray_s": ray,
            "same_outputs": _same(work / "sequential", work / "ray"), "workdir": str(work)}


def table(r: dict) -> str:
    return "\n".join([
        f"Ray executor: `maskattn reconstruct --model standin`, {r['frames']} frames at {r['size'][0]}×{r['size'][1]}, "
        f"{r['chunks']} chunks, local instance with {r['workers']:.0f} CPUs (start-up included), each run a fresh process.",
        "", "| sequential s | --executor ray s | ray ÷ sequential | same chunk files, cloud and trajectory |",
        "|---|---|---|---|",
        f"| {r['sequential_s']:.1f} | {r['ray_s']:.1f} | {r['ray_s'] / r['sequential_s']:.2f}× | "
        f"{'yes' if r['same_outputs'] else '**no**'} |"])


def write(r: dict) -> None:
    res_path = HERE / "results.json"
    results = json.loads(res_path.read_text()) if res_path.exists() else {}
    results["ray"] = r
    res_path.write_text(json.dumps(results, indent=1, default=str) + "\n")
    readme = HERE / "README.md"
    text = readme.read_text()
    text = put_block(text, START, END, table(r))
    readme.write_text(text)


if __name__ == "__main__":
    r = run()
    print(table(r))
    write(r)
