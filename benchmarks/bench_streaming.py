"""Peak memory, time and disk of `maskattn reconstruct` on long videos (issue 15): streaming Module B.

    python benchmarks/bench_streaming.py            # 300 vs 1200 frames at 96×128 (a few minutes)
    python benchmarks/bench_streaming.py --paper    # also 3565 frames at 392×518 (the paper's setting; long)
    python benchmarks/bench_streaming.py --paper-frames 720   # a shorter run at the paper's resolution
    python benchmarks/bench_streaming.py --paper --only-paper  # the paper row alone; the others stay as measured

Each run is `maskattn reconstruct --model simulated --chunk 180 --overlap 90 --stitch dense` with the
cumulative prior (read per chunk from its PNG folder), in a child process whose peak RSS comes from
its own ``VmHWM`` (the kernel's high-water mark of that address space alone; ``ru_maxrss`` from ``os.wait4`` would also count the forking parent). The synthetic clip and its prior are
made first, in other processes, and cached in ``--workdir``. Also reported: the peak RSS up to the end of
stitching (``MASKATTN_BENCH_STAGES``: the run prints its VmHWM after each stage), so what the fused
voxel grid — the output map, which grows with the scene the camera has seen — adds is shown apart;
chunk bytes per pixel and the run folder's size on disk.

Writes ``results.json["streaming"]`` and the streaming table in README.md (between its own markers), so it
can run alone; ``run_all.py`` runs the 300 / 1200 rows with the rest.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from common import put_block  # noqa: E402

START, END = "<!-- streaming:start -->", "<!-- streaming:end -->"
PAPER = (3565, (392, 518))

_CLI = "import sys; from maskattn.cli import main; sys.exit(main(sys.argv[1:]))"
_STAGES = """
import atexit, resource, sys
import maskattn.recon.pipeline as P
def _hwm():  # this process's own peak RSS in KiB: VmHWM belongs to the address space exec gave it, whereas
    try:     # ru_maxrss also counts what the forking parent held at exec (a big benchmark parent skews it)
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
def _probe(name):
    f = getattr(P, name)
    def wrap(*a, **k):
        r = f(*a, **k)
        print("STAGE", name, _hwm(), flush=True)
        return r
    setattr(P, name, wrap)
for n in ("reconstruct_chunks", "stitch", "fuse_streaming"):
    _probe(n)
atexit.register(lambda: print("PEAK", _hwm(), flush=True))
from maskattn.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _child(code: str, args: list[str]) -> dict:
    """Run python -c code args; its wall time, peak RSS (bytes) and stdout."""
    t = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=_env(), text=True)
    out, err = p.communicate()
    wall = time.perf_counter() - t
    if p.returncode:
        raise RuntimeError(f"{args[:1]} failed ({p.returncode}): {err[-2000:]}")
    return {"wall_s": wall, "stdout": out}


def _child_rss(code: str, args: list[str]) -> dict:
    t = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         env=_env(), text=True)
    out = p.stdout.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t
    if p.returncode:
        raise RuntimeError(f"{args[:1]} failed with exit code {p.returncode}")
    peak = [int(line.split()[1]) for line in out.splitlines() if line.startswith("PEAK ")]
    # the child's own VmHWM where it printed one; wait4's ru_maxrss would include the parent's RSS at exec
    return {"wall_s": wall, "peak_rss_bytes": (peak[-1] if peak else usage.ru_maxrss) * 1024, "stdout": out}


def _clip(work: Path, frames: int, size) -> Path:
    d = work / f"clip-{frames}-{size[0]}x{size[1]}"
    if not (d / "prior" / "cumulative").is_dir():
        _child(_CLI, ["synth", "--out", str(d / "synth"), "--num-frames", str(frames), "--size", str(size[0]), str(size[1]),
                      "--overwrite"])
        _child(_CLI, ["prior", "--instances", str(d / "synth" / "instances"), "--hands", "hand", "--onsets",
                      str(d / "synth" / "onsets.json"), "--mode", "cumulative", "--out", str(d / "prior"), "--overwrite"])
    return d


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def measure(work: Path, frames: int, size, chunk: int = 180, overlap: int = 90) -> dict:
    d = _clip(work, frames, size)
    run = d / "run"
    if run.exists():
        import shutil

        shutil.rmtree(run)
    r = _child_rss(_STAGES, ["reconstruct", "--frames", str(d / "synth" / "frames"), "--masks", str(d / "prior" / "cumulative"),
                             "--model", "simulated", "--chunk", str(chunk), "--overlap", str(overlap), "--stitch", "dense",
                             "--out", str(run)])
    stages = {line.split()[1]: int(line.split()[2]) * 1024 for line in r["stdout"].splitlines() if line.startswith("STAGE")}
    summary = json.loads((run / "summary.json").read_text())
    pixels = sum(len(c) for c in summary["chunks"]) * size[0] * size[1]
    per_pixel = 0  # bytes of the per-pixel arrays alone (the rest: per-frame cameras and the provenance header)
    from safetensors import safe_open

    for c in range(summary["num_chunks"]):
        with safe_open(str(run / "chunks" / f"chunk_{c:03d}.safetensors"), framework="numpy") as f:
            for k in set(f.keys()) & {"depth", "conf", "points", "rgb"}:
                t = f.get_tensor(k)
                per_pixel += t.nbytes
    import datetime

    return {"frames": frames, "size": list(size), "chunk": chunk, "overlap": overlap, "chunks": summary["num_chunks"],
            "date": datetime.date.today().isoformat(), "load_after": os.getloadavg()[0],
            "wall_s": r["wall_s"], "peak_rss_bytes": r["peak_rss_bytes"],
            "rss_after_stitch_bytes": stages.get("stitch"), "rss_after_reconstruct_bytes": stages.get("reconstruct_chunks"),
            "fused_points": summary["fused_points"], "points_in": summary["points_in"],
            "chunk_bytes": summary["chunk_bytes"], "chunk_bytes_per_pixel": summary["chunk_bytes"] / pixels,
            "pixel_array_bytes_per_pixel": per_pixel / pixels,
            "run_bytes": _du(run), "seconds": summary["seconds"],
            "spill_bytes": (summary.get("fusion_spill") or {}).get("bytes"),
            "ate_rmse": (summary.get("ate_sim3") or {}).get("rmse")}


def table(res: dict) -> str:
    m = res["machine"]
    lines = [f"Machine: {m['machine']}, {m['cpus']} CPU threads, Python {m['python']}, torch {m['torch']}, "
             f"numpy {m['numpy']}; run {m['date']}.", "",
             "`maskattn reconstruct --model simulated --chunk 180 --overlap 90 --stitch dense`, cumulative prior read "
             "per chunk; peak RSS of the reconstruct process alone (its own VmHWM).", "",
             "| frames | size | chunks | peak RSS | RSS up to stitching | fused points | wall | chunk B/px | run on disk | fusion runs on disk (while fusing) | ATE | measured |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        st = "–" if r["rss_after_stitch_bytes"] is None else f"{r['rss_after_stitch_bytes'] / 1e9:.2f} GB"
        ate = "–" if r["ate_rmse"] is None else f"{r['ate_rmse']:.4g}"
        spill = "–" if r.get("spill_bytes") is None else f"{r['spill_bytes'] / 1e9:.2f} GB"
        when = r.get("date", m["date"]) + ("" if r.get("load_after") is None else f", load {r['load_after']:.1f} after")
        lines.append(f"| {r['frames']} | {r['size'][0]}×{r['size'][1]} | {r['chunks']} | {r['peak_rss_bytes'] / 1e9:.2f} GB | "
                     f"{st} | {r['fused_points'] / 1e6:.2f} M | {r['wall_s']:.0f} s | {r['chunk_bytes_per_pixel']:.2f} | "
                     f"{r['run_bytes'] / 1e9:.2f} GB | {spill} | {ate} | {when} |")
    rows = {(r["frames"], tuple(r["size"])): r for r in res["rows"]}
    small, big = rows.get((300, (96, 128))), rows.get((1200, (96, 128)))
    lines += ["", "| target | measured | verdict |", "|---|---|---|"]
    if small and big:
        ratio = big["peak_rss_bytes"] / small["peak_rss_bytes"]
        before = (big["rss_after_stitch_bytes"] or 0) / max(small["rss_after_stitch_bytes"] or 1, 1)
        lines.append(f"| peak RSS at 4× the frames ≤ 1.15× (1200 vs 300, 96×128) | {ratio:.2f}× "
                     f"({before:.2f}× up to stitching; fused voxels {big['fused_points'] / small['fused_points']:.1f}×) | "
                     + ("met" if ratio <= 1.15 else "**missed**") + " |")
    paper = [r for r in res["rows"] if tuple(r["size"]) == PAPER[1]]
    for r in paper:
        full = r["frames"] == PAPER[0]
        lines.append(f"| paper scale (3565 frames, 392×518) ≤ 6 GB peak RSS | {r['peak_rss_bytes'] / 1e9:.2f} GB at "
                     f"{r['frames']} frames{'' if full else ' (a shorter run at the paper resolution, not the full clip)'} | "
                     + (("met" if r["peak_rss_bytes"] <= 6e9 else "**missed**") if full else "not measured at 3565") + " |")
    worst = max(res["rows"], key=lambda r: r["chunk_bytes_per_pixel"])
    arrays = max(r["pixel_array_bytes_per_pixel"] for r in res["rows"])
    lines.append(f"| chunk files ≤ 8 B/px, metrics unchanged (tests/test_chunkfile.py) | {arrays:.2f} B/px of per-pixel "
                 f"arrays (float32 depth + confidence; points rebuilt; colours from the frames); with each frame's "
                 f"camera and the provenance header {worst['chunk_bytes_per_pixel']:.3f} B/px at "
                 f"{worst['size'][0]}×{worst['size'][1]} | " + ("met" if arrays <= 8 else "**missed**")
                 + (" (the per-frame cameras and header add the rest)" if worst["chunk_bytes_per_pixel"] > 8 else "") + " |")
    return "\n".join(lines)


def write(res: dict) -> None:
    path = HERE / "results.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data["streaming"] = res
    path.write_text(json.dumps(data, indent=1))
    readme = HERE / "README.md"
    text = readme.read_text()
    md = table(res)
    text = put_block(text, START, END, md, "### Long videos in bounded memory (`bench_streaming.py`)\n\n")
    readme.write_text(text)
    print(md)


def main(quick: bool = False, paper_frames: int | None = None, work: Path | None = None, only_paper: bool = False) -> dict:
    """``only_paper``: measure the paper-resolution row alone and keep the other rows of results.json."""
    from common import machine

    work = Path(work or os.environ.get("MASKATTN_BENCH_WORK", "/tmp/maskattn-bench-streaming"))
    work.mkdir(parents=True, exist_ok=True)
    if only_paper:
        old = json.loads((HERE / "results.json").read_text()).get("streaming", {}) if (HERE / "results.json").exists() else {}
        rows = [r for r in old.get("rows", []) if tuple(r["size"]) != PAPER[1]]
    else:
        rows = [measure(work, n, (96, 128)) for n in ((300, 1200) if not quick else (300,))]
    if paper_frames:
        rows.append(measure(work, paper_frames, PAPER[1]))
    return {"machine": machine(), "rows": rows}


if __name__ == "__main__":
    args = sys.argv[1:]
    frames = PAPER[0] if "--paper" in args else (int(args[args.index("--paper-frames") + 1]) if "--paper-frames" in args else None)
    work = args[args.index("--workdir") + 1] if "--workdir" in args else None
    write(main("--quick" in args, frames, work, only_paper="--only-paper" in args))
