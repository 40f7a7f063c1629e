"""Voxel fusion throughput, with Open3D's voxel down-sampling of the very same points as the anchor.

    python benchmarks/bench_fusion.py [--quick] [--write]

Three inputs of ``n`` coloured points (10 M; 2 M with ``--quick``): depth-map points in pixel order at
2 cm voxels (what fusion gets in the pipeline: 24 synthetic frames at 518×392, repeated), a surface-like
map in random order (walls of a 10 m room with 1 cm noise, 2 cm voxels) and uniform points in a 10 m cube
at 5 cm voxels in random order (nearly every voxel new: the worst case). maskattn's ``VoxelFusion`` gets
them in 10 ``add`` calls (streaming, as the pipeline feeds it) and then ``result()``; Open3D's
``PointCloud.voxel_down_sample`` (the legacy, single-threaded one; also averaging points and colours per
voxel) gets them all at once, its conversion from numpy timed apart and not counted. Both run in turn in
each round, on one thread (OMP_NUM_THREADS=1); medians over 2 rounds.

Open3D is a benchmark-only dependency (``pip install maskattn[bench]``); without it the Open3D columns
say so. ``--write`` puts the table into benchmarks/README.md (between the fusion markers) and the numbers
into results.json under ``pipeline.fusion``, and rewrites the results table from results.json.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import machine, put_block  # noqa: E402

from maskattn.geometry import backproject  # noqa: E402
from maskattn.recon.fusion.voxel import VoxelFusion  # noqa: E402
from maskattn.testing import synthetic_sequence  # noqa: E402

START, END = "<!-- fusion:start -->", "<!-- fusion:end -->"


def depth_map_points(n):
    """~n points back-projected from synthetic depth maps, in pixel order — what ``fuse_chunks`` feeds the fusion."""
    seq = synthetic_sequence(24, (392, 518), seed=0, motion="walk")
    pts = np.concatenate([backproject(seq.depth[t].astype(float), seq.intrinsics, seq.cam2world[t]).reshape(-1, 3)
                          for t in range(24)])
    reps = -(-n // len(pts))
    return np.concatenate([pts] * reps)[:n]


def inputs(n):
    """name → (points (n, 3) float64, voxel), and the colours (n, 3) uint8 they share (the old bench's draws)."""
    rng = np.random.default_rng(0)
    cols = rng.integers(0, 255, size=(n, 3), dtype=np.uint8)
    uniform = rng.uniform(-5, 5, size=(n, 3))
    wall = rng.integers(0, 4, n)
    u, h = rng.uniform(-5, 5, n), rng.uniform(0, 3, n)
    surface = np.stack([np.where(wall < 2, u, np.where(wall == 2, -5.0, 5.0)), h,
                        np.where(wall < 2, np.where(wall == 0, -5.0, 5.0), u)], 1) + rng.normal(0, 0.01, (n, 3))
    return {"depth_map": (depth_map_points(n), 0.02), "surface": (surface, 0.02), "uniform": (uniform, 0.05)}, cols


def maskattn_fuse(pts, cols, voxel, parts=10, spill_dir=None):
    """``spill_dir``: fuse as ``reconstruct`` does — at most 1 M voxels in memory, the rest in sorted runs on
    disk, read out slab by slab (the runs are removed after)."""
    f = VoxelFusion(voxel, spill_dir=spill_dir)
    step = -(-len(pts) // parts)
    for k in range(0, len(pts), step):
        f.add(pts[k:k + step], cols[k:k + step])
    res = f.result()
    f.close()
    return res


def bench(n=10_000_000, rounds=3):
    try:
        import open3d as o3d
    except ImportError as err:  # benchmark-only dependency
        o3d, why = None, f"Open3D not installed ({err.__class__.__name__}: {err}); pip install 'maskattn[bench]'"
    data, cols = inputs(n)
    out = {"points": n, "rounds": rounds, "machine": machine(), "load_before": os.getloadavg()[0], "kernel": _kernel(),
           "open3d": None if o3d is None else o3d.__version__, "inputs": {}}
    if o3d is None:
        out["open3d_note"] = why
    for name, (pts, voxel) in data.items():
        ours, spilling, theirs, conv = [], [], [], []
        row = {"voxel": voxel}
        for _ in range(rounds):
            t = time.perf_counter()
            res = maskattn_fuse(pts, cols, voxel)
            ours.append(time.perf_counter() - t)
            row["voxels"] = len(res)
            with tempfile.TemporaryDirectory() as spill:
                t = time.perf_counter()
                spilled = maskattn_fuse(pts, cols, voxel, spill_dir=spill)
                spilling.append(time.perf_counter() - t)
            row["spilled_same"] = bool(np.array_equal(spilled.points(), res.points())
                                       and np.array_equal(spilled.colors(), res.colors()))
            del spilled
            if o3d is not None:
                t = time.perf_counter()
                pc = o3d.geometry.PointCloud()
                pc.points = o3d.utility.Vector3dVector(pts)
                pc.colors = o3d.utility.Vector3dVector(cols / 255.0)
                conv.append(time.perf_counter() - t)
                t = time.perf_counter()
                down = pc.voxel_down_sample(voxel)
                theirs.append(time.perf_counter() - t)
                row["open3d_voxels"] = len(down.points)
                del pc, down
        row["points_per_s"] = n / statistics.median(ours)
        row["seconds"] = ours
        row["spilling_points_per_s"], row["spilling_seconds"] = n / statistics.median(spilling), spilling
        if theirs:
            row["open3d_points_per_s"] = n / statistics.median(theirs)
            row["open3d_seconds"], row["open3d_conversion_s"] = theirs, statistics.median(conv)
            row["vs_open3d"] = statistics.median(b / a for a, b in zip(ours, theirs))
        out["inputs"][name] = row
        print(name, {k: v for k, v in row.items() if not k.endswith("seconds")}, flush=True)
    out["load_after"] = os.getloadavg()[0]
    # the keys the results table reads
    out["depth_map_points_per_s"] = out["inputs"]["depth_map"]["points_per_s"]
    out["surface_points_per_s"] = out["inputs"]["surface"]["points_per_s"]
    out["points_per_s"] = out["inputs"]["uniform"]["points_per_s"]
    return out


LABELS = {"depth_map": "depth-map points in pixel order, 2 cm", "surface": "surface-like map, random order, 2 cm",
          "uniform": "uniform in a 10 m cube, random order, 5 cm (nearly every voxel new)"}


def _kernel() -> str:
    """Which per-batch sums ``VoxelFusion`` runs: the numba kernel (``maskattn[fast]``) or numpy (same bits)."""
    from maskattn.recon.fusion.voxel import _compiled_kernel
    return f"numba {__import__('numba').__version__} kernel" if _compiled_kernel() is not None else "numpy (no numba)"


def table(res) -> str:
    m = res["machine"]
    o3d = f"Open3D {res['open3d']}" if res["open3d"] else "Open3D: not installed"
    lines = [f"Machine: {m['machine']}, {os.cpu_count()} CPU threads (one used: OMP_NUM_THREADS=1), Python {m['python']}, "
             f"torch {m['torch']}, numpy {m['numpy']}, {o3d}; fusion: {res.get('kernel', 'numpy')}; {res['points'] / 1e6:g} M points per input, "
             f"median of {res['rounds']} rounds; run {m['date']}, 1-minute load average "
             f"{res.get('load_before', float('nan')):.1f} before and {res.get('load_after', float('nan')):.1f} after "
             "(a shared machine: absolute numbers move with the load, the ratio to Open3D in the same round much less).", "",
             "| input | voxels | maskattn M points/s | spilling beyond 1 M voxels (as `reconstruct`), M points/s | Open3D M points/s | maskattn ÷ Open3D throughput | ≥ 10 M/s | ≥ Open3D |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in res["inputs"].items():
        ours = r["points_per_s"] / 1e6
        if "open3d_points_per_s" in r:
            theirs, ratio = f"{r['open3d_points_per_s'] / 1e6:.2f}", f"{r['vs_open3d']:.2f}×"
            beat = "met" if r["vs_open3d"] >= 1 else "**missed**"
        else:
            theirs, ratio, beat = "–", "–", "not measured"
        spill = "–" if "spilling_points_per_s" not in r else (
            f"{r['spilling_points_per_s'] / 1e6:.2f}" + ("" if r.get("spilled_same") else " (**different result**)"))
        lines.append(f"| {LABELS[name]} | {r['voxels']} | {ours:.2f} | {spill} | {theirs} | {ratio} | "
                     f"{'met' if ours >= 10 else '**missed**'} | {beat} |")
    if res.get("open3d_note"):
        lines += ["", f"Open3D row skipped: {res['open3d_note']}."]
    return "\n".join(lines)


def write(res) -> None:
    import results_table

    md = table(res)
    readme = HERE / "README.md"
    text = readme.read_text()
    text = put_block(text, START, END, md)
    results = HERE / "results.json"
    if results.exists():  # the results table's fusion rows come from here
        saved = json.loads(results.read_text())
        saved["pipeline"]["fusion"] = res
        results.write_text(json.dumps(saved, indent=1))
        block = results_table.table(saved["attention"], saved["pipeline"])
        text = put_block(text, results_table.TABLE_START, results_table.TABLE_END, block)
    readme.write_text(text)


def main(quick: bool = False) -> dict:
    return bench(2_000_000 if quick else 10_000_000, rounds=2)


if __name__ == "__main__":
    res = main("--quick" in sys.argv)
    print(table(res))
    if "--write" in sys.argv:
        write(res)
