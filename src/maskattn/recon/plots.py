"""Pictures of a run: each overlap's camera centres before and after its Sim(3) (like the paper's overlap
figure, RMSE in the title) and a top-down view of the whole trajectory, against ground truth when given."""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.recon.sim3 import apply_sim3

__all__ = ["plot_overlaps", "plot_trajectory"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _top(p):
    return p[:, 0], p[:, 2]  # x right, z forward: a bird's-eye view for OpenCV cameras with y down


def plot_overlaps(path, outputs, result, max_panels: int = 8) -> None:
    """Per transition: the stitched trajectory's overlap centres, the new chunk's raw centres, and aligned ones."""
    plt = _plt()
    trans = result.transitions[:max_panels]
    if not trans:
        return
    fig, axes = plt.subplots(1, len(trans), figsize=(3.2 * len(trans), 3.2), squeeze=False)
    poses = dict(zip(result.frames.tolist(), result.cam2world))
    for ax, tr in zip(axes[0], trans):
        cur, prev = outputs[tr.chunk], outputs[tr.chunk - 1]
        frames = np.intersect1d(prev.frames, cur.frames)
        raw = cur.cam2world[np.searchsorted(cur.frames, frames), :3, 3]
        ref = np.stack([poses[int(f)][:3, 3] for f in frames])
        aligned = apply_sim3(result.sims[tr.chunk], raw)
        ax.plot(*_top(ref), "k.-", label="stitched", lw=1)
        ax.plot(*_top(raw), ".", color="tab:red", alpha=0.5, label="chunk (raw)")
        ax.plot(*_top(aligned), "x", color="tab:blue", label="chunk (aligned)")
        ax.set_title(f"{tr.chunk - 1}→{tr.chunk}: {tr.rmse_before:.3g} → {tr.rmse_after:.3g}"
                     + (" (degenerate)" if tr.degenerate else ""), fontsize=8)
        ax.set_aspect("equal", "datalim")
        ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6)
    fig.suptitle("overlap camera centres before / after Sim(3) (RMSE)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def plot_trajectory(path, result, gt=None) -> None:
    """Top-down trajectory; with ``gt`` (N, 4, 4) for the same frames, also the Sim(3)-aligned ground truth."""
    from maskattn.recon.sim3 import align_poses

    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    if gt is not None:
        gt = np.asarray(gt)[result.frames]
        est = align_poses(result.cam2world, gt)
        ax.plot(*_top(gt[:, :3, 3]), "k-", lw=2, alpha=0.4, label="ground truth")
        ax.plot(*_top(est[:, :3, 3]), "-", color="tab:blue", lw=1, label=f"stitched ({result.method}, Sim(3)-aligned)")
    else:
        ax.plot(*_top(result.cam2world[:, :3, 3]), "-", color="tab:blue", lw=1, label=f"stitched ({result.method})")
    ax.set_aspect("equal", "datalim")
    ax.legend(fontsize=7)
    ax.set_title("trajectory, top-down (x, z)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
