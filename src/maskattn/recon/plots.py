"""Pictures of a run that explain themselves.

``overlaps.png``: one panel per transition in a grid, each zoomed on the stitched and the aligned overlap
camera centres (the raw centres of the new chunk usually lie far away, in that chunk's own frame; the panel
says where), with the RMSE before → after and the scale in its title.

``trajectory.png``: the top-down trajectory with labelled axes and units, start and end, the first frame of
each chunk and every degenerate transition (``Transition.status``); with ground truth the Sim(3)-aligned estimate against
it and the ATE in the title; beside it each chunk's Sim(3) scale, which shows a scale collapse at a glance —
and when the trajectory collapses, the picture says so and why.

Example::

    >>> import tempfile, pathlib
    >>> from maskattn.testing import synthetic_sequence, simulate_chunk_outputs
    >>> from maskattn.recon.plan.chunks import plan_chunks
    >>> from maskattn.recon.stitching.dispatch import stitch
    >>> seq = synthetic_sequence(24, (24, 32), motion="walk")
    >>> outs, _ = simulate_chunk_outputs(seq, plan_chunks(24, 12, 6))
    >>> res = stitch(outs, method="centers")
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> plot_trajectory(d / "t.png", res, seq.cam2world, outputs=outs)["ate_rmse"] < 1e-6
    True
    >>> plot_overlaps(d / "o.png", outs, res)["panels"]
    2
"""

from __future__ import annotations

import textwrap

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.recon.stitching.sim3 import apply_sim3

__all__ = ["plot_overlaps", "plot_trajectory", "scene_sizes", "scale_collapse"]

COLLAPSE_RATIO = 0.2  # a chunk whose stitched scene is below 1/5 of the largest chunk's is flagged as collapsed
STATUS_COLOURS = {"degenerate": "tab:red", "fallback": "tab:orange", "ok": "black"}  # Transition.status
# what to try after a scale collapse depends on what was run: never advise the stitcher that collapsed
COLLAPSE_ADVICE = {
    "centers": "Try --stitch dense (static pixel correspondences) or --stitch graph.",
    "dense": "Try --stitch graph (one Sim(3) per chunk over every overlapping pair), or a longer --overlap.",
    "graph": "Try a longer --overlap, and check that the prior leaves static pixels in every overlap.",
}


def _status_text(tr) -> str:
    if tr.degenerate:
        return f"degenerate: {tr.why}"
    return f"fallback to the {tr.used} evidence: {'; '.join(tr.flags)}"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _top(p):
    return p[:, 0], p[:, 2]  # x right, z forward: a bird's-eye view for OpenCV cameras with y down


def _save(fig, path, plt) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def scene_sizes(outputs, sims) -> np.ndarray:
    """Each chunk's scene size in the stitched frame: its Sim(3) scale × its median valid depth.

    A reconstructor's own scale may change from chunk to chunk, so the Sim(3) scale alone says nothing;
    the scene the chunk sees, measured in the stitched frame, should not shrink by orders of magnitude
    within one video.

    >>> import numpy as np
    >>> from maskattn.recon.types import ChunkOutput
    >>> def chunk(d):
    ...     return ChunkOutput([0], np.full((1, 2, 2), d), np.eye(3)[None], np.eye(4)[None], np.zeros((1, 2, 2, 3)),
    ...                        np.ones((1, 2, 2)))
    >>> scene_sizes([chunk(2.0), chunk(4.0)], [(1.0, np.eye(3), np.zeros(3)), (0.5, np.eye(3), np.zeros(3))]).tolist()
    [2.0, 2.0]
    """
    out = []
    for o, (s, _, _) in zip(outputs, sims):
        v = o.valid()
        out.append(float(s) * float(np.median(o.depth[v])) if v.any() else np.nan)
    return np.asarray(out)


def scale_collapse(sizes, ratio: float = COLLAPSE_RATIO) -> list[int]:
    """Chunks whose scene size (``scene_sizes``) is below ``ratio`` × the largest chunk's: their cameras and
    points shrink towards one point in the stitched frame. A heuristic for the picture only (a real scene's
    depth may vary a few times within a video, hardly five times between neighbouring stretches).

    >>> scale_collapse([1.0, 0.9, 1e-4, 0.5])
    [2]
    """
    s = np.asarray(sizes, float)
    ok = np.isfinite(s)
    if not ok.any():
        return []
    return [int(c) for c in np.flatnonzero(ok & (s < ratio * np.max(s[ok])))]


def _zoom(ax, pts, margin: float = 0.15) -> tuple:
    """Fit the axes to the top-down projection of ``pts`` (equal aspect), with a margin; returns (lo, hi) per axis."""
    x, z = _top(pts)
    cx, cz = (x.max() + x.min()) / 2, (z.max() + z.min()) / 2
    half = max(x.max() - x.min(), z.max() - z.min(), 1e-9) * (0.5 + margin)
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cz - half, cz + half)
    ax.set_aspect("equal", "box")
    return (cx - half, cx + half), (cz - half, cz + half)


def plot_overlaps(path, outputs, result, max_panels: int = 12, columns: int = 4) -> dict:
    """Per transition, zoomed on the stitched (black) and aligned (blue) overlap centres; raw centres (red) are
    drawn where they fall inside the panel, and the title says how far away they are otherwise.

    Shows the first ``max_panels`` transitions plus every flagged one beyond them (the title says which are
    left out). A panel's title names its transition's ``status`` in red (degenerate) or orange (fallback),
    the words of ``summary.json``. Returns ``{"panels": n, "transitions": total, "flagged": {chunk: status}}``
    (the panels with a status line); writes nothing without transitions."""
    plt = _plt()
    allt = list(result.transitions)
    if not allt:
        return {"panels": 0, "transitions": 0, "flagged": {}}
    trans = allt[:max_panels] + [t for t in allt[max_panels:] if t.flags][: max(0, 2 * columns)]
    cols = min(columns, len(trans))
    rows = -(-len(trans) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.7 * rows + 0.6), squeeze=False)
    poses = dict(zip(result.frames.tolist(), result.cam2world))
    for ax, tr in zip(axes.flat, trans):
        cur, prev = outputs[tr.chunk], outputs[tr.chunk - 1]
        frames = np.intersect1d(prev.frames, cur.frames)
        raw = cur.cam2world[np.searchsorted(cur.frames, frames), :3, 3]
        ref = np.stack([poses[int(f)][:3, 3] for f in frames])
        aligned = apply_sim3(result.sims[tr.chunk], raw)
        (x0, x1), (z0, z1) = _zoom(ax, np.concatenate([ref, aligned]))
        ax.plot(*_top(ref), "k.-", lw=1, ms=4, label="stitched so far")
        ax.plot(*_top(aligned), "x", color="tab:blue", ms=5, label=f"chunk {tr.chunk} aligned")
        rx, rz = _top(raw)
        inside = (rx >= x0) & (rx <= x1) & (rz >= z0) & (rz <= z1)
        if inside.any():
            ax.plot(rx[inside], rz[inside], ".", color="tab:red", alpha=0.6, label=f"chunk {tr.chunk} raw")
        note = ""
        if not inside.all():
            d = float(np.linalg.norm(raw.mean(0) - ref.mean(0)))
            note = f"\nraw centres: {(~inside).sum()}/{len(raw)} off-panel, {d:.3g} away"
        flag = "\n" + textwrap.fill(_status_text(tr), 48) if tr.flags else ""
        ax.set_title(f"chunk {tr.chunk - 1}→{tr.chunk}, {len(frames)} frames, s={tr.scale:.3g}\n"
                     f"RMSE {tr.rmse_before:.3g} → {tr.rmse_after:.3g}" + note + flag, fontsize=7,
                     color=STATUS_COLOURS[tr.status])
        ax.set_xlabel("x (units of chunk 0)", fontsize=7)
        ax.set_ylabel("z (units of chunk 0)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.locator_params(nbins=5)
        ax.legend(fontsize=6, loc="best")
    for ax in axes.flat[len(trans):]:
        ax.axis("off")
    shown = f"{len(trans)} of {len(allt)} transitions" + ("" if len(trans) == len(allt) else
                                                          f" (first {max_panels} and the flagged ones)")
    fig.suptitle(f"overlap camera centres, top-down, before / after each chunk's Sim(3) ({result.method}); {shown}",
                 fontsize=9)
    fig.tight_layout()
    _save(fig, path, plt)
    return {"panels": len(trans), "transitions": len(allt), "flagged": {t.chunk: t.status for t in trans if t.flags}}


def plot_trajectory(path, result, gt=None, outputs=None) -> dict:
    """Top-down trajectory with start / end and flagged transitions; with ``outputs`` (the chunks) also each
    chunk's first frame and, in a second panel, each chunk's scene size in the stitched frame (a collapse in
    scale shows there and is explained under the plot); with ``gt`` (N, 4, 4) for all frames, the
    Sim(3)-aligned estimate against it and the ATE in the title. Returns what it drew: ``ate_rmse`` (None
    without ``gt``), ``collapsed`` (chunks whose scene shrank, see ``scale_collapse``), ``degenerate``
    (chunks whose incoming transition is degenerate, ``Transition.status``), ``advice`` (what the collapse
    box suggests, for this run's stitcher; None without a collapse)."""
    from maskattn.recon.stitching.sim3 import align_poses

    plt = _plt()
    chunks = None if outputs is None else [o.frames for o in outputs]
    if outputs is None:
        fig, ax = plt.subplots(figsize=(6, 5))
    else:
        fig, (ax, axs) = plt.subplots(1, 2, figsize=(10.5, 5), gridspec_kw={"width_ratios": [1.5, 1]})
    frames = np.asarray(result.frames)
    ate_rmse = None
    if gt is not None:
        g = np.asarray(gt)[frames]
        est = align_poses(result.cam2world, g)[:, :3, 3]
        ate_rmse = float(np.sqrt(np.mean(np.sum((est - g[:, :3, 3]) ** 2, axis=1))))
        ax.plot(*_top(g[:, :3, 3]), "k-", lw=3, alpha=0.3, label="ground truth")
        units = "units of the ground truth"
        label = "estimate, Sim(3)-aligned to ground truth"
    else:
        est = result.cam2world[:, :3, 3]
        units = "units of chunk 0"
        label = "estimate"
    ax.plot(*_top(est), "-", color="tab:blue", lw=1.2, label=label)
    ax.plot(*_top(est[:1]), "o", color="tab:green", ms=9, label=f"start (frame {frames[0]})", zorder=5)
    ax.plot(*_top(est[-1:]), "s", color="tab:red", ms=8, label=f"end (frame {frames[-1]})", zorder=5)
    pos = {int(f): i for i, f in enumerate(frames)}
    if chunks is not None and len(chunks) > 1:
        starts = [pos[int(c[0])] for c in chunks[1:] if int(c[0]) in pos]
        ax.plot(*_top(est[starts]), "|", color="tab:purple", ms=14, mew=2, label="first frame of a chunk")
        for c, i in enumerate(starts, start=1):
            ax.annotate(str(c), (est[i, 0], est[i, 2]), fontsize=6, color="tab:purple", xytext=(3, 3),
                        textcoords="offset points")
    degenerate = [t for t in result.transitions if t.degenerate]
    if degenerate and chunks is not None:
        for k, t in enumerate(degenerate):
            idx = [pos[int(f)] for f in np.intersect1d(chunks[t.chunk - 1], chunks[t.chunk]) if int(f) in pos]
            ax.plot(*_top(est[idx]), "o", mfc="none", color=STATUS_COLOURS["degenerate"], ms=7,
                    label="overlap of a degenerate transition" if k == 0 else None)
    ax.set_xlabel(f"x ({units})")
    ax.set_ylabel(f"z, forward ({units})")
    ax.set_aspect("equal", "datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    title = f"camera trajectory, top-down (x, z); {result.method} stitching, {len(frames)} frames"
    if ate_rmse is not None:
        title += f"\nATE (Sim(3)-aligned) RMSE = {ate_rmse:.4g} {units.replace('units of the ', '')} units"
    ax.set_title(title, fontsize=9)

    collapsed, advice = [], None
    if outputs is not None:
        sizes = scene_sizes(outputs, result.sims)
        collapsed = scale_collapse(sizes)
        axs.bar(np.arange(len(sizes)), sizes, color=["tab:red" if c in collapsed else "tab:gray"
                                                     for c in range(len(sizes))])
        for k, t in enumerate(degenerate):
            axs.axvline(t.chunk, color=STATUS_COLOURS["degenerate"], ls="--", lw=1,
                        label="degenerate transition into it" if k == 0 else None)
        axs.set_xlabel("chunk")
        axs.set_ylabel("median depth × Sim(3) scale (units of chunk 0)")
        axs.set_title("each chunk's scene size in the stitched frame\n(red: collapsed, < "
                      f"{COLLAPSE_RATIO:g}× the largest)", fontsize=8)
        axs.grid(alpha=0.3, axis="y")
        if degenerate:
            axs.legend(fontsize=7)
    if collapsed:
        first = collapsed[0]
        advice = COLLAPSE_ADVICE.get(result.method, COLLAPSE_ADVICE["graph"])
        why = next((t.why for t in reversed(result.transitions) if t.chunk <= first and t.degenerate), None)
        msg = (f"SCALE COLLAPSE: from chunk {first} (frame {int(chunks[first][0])}) on, the stitched scene is "
               f"{sizes[first] / np.nanmax(sizes):.2g}× the largest chunk's;\nthe cameras there move that much "
               "less than they should, so the trajectory seems to stop."
               + (f"\nDegenerate transition before it: {why}." if why else "")
               + "\n" + advice)
        fig.text(0.5, 0.01, msg, ha="center", va="bottom", fontsize=8, color="tab:red",
                 bbox={"facecolor": "white", "edgecolor": "tab:red"})
        fig.tight_layout(rect=(0, 0.14, 1, 1))
    else:
        fig.tight_layout()
    _save(fig, path, plt)
    return {"ate_rmse": ate_rmse, "collapsed": collapsed, "degenerate": [t.chunk for t in degenerate], "advice": advice}
