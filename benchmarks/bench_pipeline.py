"""Speed of the parts around the model: the prior, stitching, fusion, the synthetic renderer.

    python benchmarks/bench_pipeline.py
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fusion import bench as bench_fusion  # noqa: E402  (fusion, with Open3D as the anchor)
from common import machine, once  # noqa: E402

from maskattn.geometry import backproject, look_at  # noqa: E402
from maskattn.prior import dynamic_prior  # noqa: E402
from maskattn.recon import ChunkOutput, plan_chunks, stitch  # noqa: E402
from maskattn.testing import synthetic_sequence  # noqa: E402


def bench_prior(frames=20, size=1408, instances=10):
    rng = np.random.default_rng(0)
    inst = {}
    for t in range(frames):
        inst[t] = {}
        for tid in range(1, instances + 1):
            m = np.zeros((size, size), bool)
            y, x = rng.integers(0, size - 300, 2)
            m[y:y + 250, x:x + 200] = True
            inst[t][tid] = m
    onsets = {tid: 3 for tid in range(3, instances + 1)}
    off = once(lambda: dynamic_prior(inst, {1, 2}, onsets), repeats=3)
    on = once(lambda: dynamic_prior(inst, {1, 2}, onsets, near_hand=(30, 0.2)), repeats=3)
    return {"size": f"{size}x{size}", "instances": instances, "frames_per_s": frames / off,
            "frames_per_s_near_hand": frames / on}


def _chunks(C=40, K=180, O=90, hw=(8, 8)):
    """40 chunks of the paper's size (3565 frames) on a smooth path, tiny depth maps: stitching cost only."""
    n = (C - 1) * (K - O) + K
    H, W = hw
    Kmat = np.array([[8.0, 0, W / 2], [0, 8.0, H / 2], [0, 0, 1]])
    poses = np.stack([look_at([np.sin(t / 200), 0.1 * np.cos(t / 50), t / 300], [np.sin(t / 200) + 1, 0.5, t / 300 + 3])
                      for t in range(n)])
    outs = []
    for idx in plan_chunks(n, K, O)[:C]:
        d = np.full((len(idx), H, W), 2.0, np.float32)
        pts = np.stack([backproject(d[k], Kmat, poses[f]) for k, f in enumerate(idx)]).astype(np.float32)
        outs.append(ChunkOutput(idx, d, np.repeat(Kmat[None], len(idx), 0), poses[idx], pts, np.ones_like(d)))
    return outs


def bench_stitch():
    outs = _chunks()
    centres = once(lambda: stitch(outs, method="centers"), repeats=3)
    two = _chunks(C=2, hw=(37, 37))  # 90 overlap frames × 37×37 points
    dense = once(lambda: stitch(two, method="dense", iters=5, max_points=10 ** 9), repeats=3)
    return {"centers_40_chunks_s": centres, "dense_per_transition_s": dense, "dense_points": 90 * 37 * 37}


def bench_synthetic():
    return {"frames": 120, "size": "128x128", "seconds": once(lambda: synthetic_sequence(120, (128, 128)), repeats=2)}


def main(quick: bool = False) -> dict:
    return {"machine": machine(), "prior": bench_prior(frames=8 if quick else 20), "stitch": bench_stitch(),
            "fusion": bench_fusion(2_000_000 if quick else 10_000_000), "synthetic": bench_synthetic()}


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(json.dumps(main("--quick" in sys.argv), indent=1))
