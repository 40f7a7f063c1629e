"""A bar chart of several runs' key metrics side by side: one panel per metric that differs between the runs.

Each bar is labelled with its value; each panel title says whether lower (↓) or higher (↑) is better.
Panels whose value is the same for every run are left out and named in a note at the bottom, so that
identical panels do not look like evidence; metrics no run computed (no ground truth, no evaluation masks)
are named apart as "not computed", never as identical.

Example::

    >>> keep, same = panels([{"table2": {"B_static": 0.1}}, {"table2": {"B_static": 0.1}}])   # identical: no panel
    >>> keep, "B_static" in same
    ([], True)
    >>> [label for label, _, _ in panels([{"table2": {"B_static": 0.1}}, {"table2": {"B_static": 0.2}}])[0]]
    ['B_static']
    >>> "F-score" in panels([{}, {}])[1], "F-score" in not_computed([{}, {}])
    (False, True)
"""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path

__all__ = ["plot_comparison", "panels", "not_computed", "run_labels", "KEYS"]

# (label, path into metrics.json, lower is better)
KEYS = [("ATE sim3", ("trajectory", "ate_sim3", "rmse"), True), ("RPE trans", ("trajectory", "rpe", "trans", "rmse"), True),
        ("e_cen_mean", ("table2", "e_cen_mean"), True), ("B_static", ("table2", "B_static"), True),
        ("D_static", ("table2", "D_static"), False), ("C_den (foot)", ("table3", "footprint", "C_den"), True),
        ("C_od (foot)", ("table3", "footprint", "C_od"), True), ("A_all (foot)", ("table3", "footprint", "A_all"), True),
        ("F-score", ("fused_map", "f_score"), False), ("ghost rate", ("fused_map", "ghost_rate"), True),
        ("accuracy", ("fused_map", "accuracy"), True)]


def _get(m, path):
    for k in path:
        if not isinstance(m, dict) or m.get(k) is None:
            return None
        m = m[k]
    return float(m) if isinstance(m, (int, float)) and np.isfinite(m) else None


def panels(metrics: list):
    """(the KEYS whose values differ between runs, the labels of those that some run computed and that do not
    differ); a metric no run computed is in neither (``not_computed``)."""
    keep, same = [], []
    for label, path, lower in KEYS:
        vals = [_get(m, path) for m in metrics]
        present = [v for v in vals if v is not None]
        if present and (len(present) < len(vals) or not np.allclose(present, present[0], rtol=1e-9, atol=0)):
            keep.append((label, path, lower))
        elif present:
            same.append(label)
    return keep, same


def _spread(vals) -> float:
    """How far apart the runs are on one metric, relative to its size (a run without it: the most)."""
    present = [v for v in vals if v is not None]
    if len(present) < len(vals):
        return float("inf")
    scale = max(abs(float(np.mean(present))), 1e-12)
    return (max(present) - min(present)) / scale


def not_computed(metrics: list) -> list[str]:
    """The labels of the KEYS that no run has a value for."""
    return [label for label, path, _ in KEYS if all(_get(m, path) is None for m in metrics)]


def run_labels(runs: dict) -> list[str]:
    """Each run's name with the variant and stitcher that made it (from its metrics' provenance), unless the name
    already says them: ``runs/a`` and ``runs/b`` are told apart by what they are, not by where they lie.

        >>> run_labels({"a": {"provenance": {"variant": "none", "stitcher": "dense"}}, "none-dense": {}})
        ['a · none, dense', 'none-dense']
    """
    labels = []
    for name, m in runs.items():
        p = (m or {}).get("provenance") or {}
        said = [str(p[k]) for k in ("variant", "stitcher") if p.get(k) and str(p[k]) not in name]
        labels.append(f"{name} · {', '.join(said)}" if said else name)
    return labels


def plot_comparison(path, runs: dict) -> None:
    """One panel per differing metric, one labelled bar per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(runs)
    keep, same = panels(list(runs.values()))
    keep.sort(key=lambda k: -_spread([_get(runs[r], k[1]) for r in names]))  # the metrics that differ most lead
    n = max(len(keep), 1)
    cols = min(n, 4)
    rows = int(np.ceil(n / cols))
    width = max(3.0 * cols, 7.5)  # one panel, or none, still leaves room for the notes and run names
    fig, axes = plt.subplots(rows, cols, figsize=(width, 2.9 * rows + 1.0), squeeze=False)
    for ax in axes.ravel()[len(keep):]:
        ax.axis("off")
    for ax, (label, key, lower) in zip(axes.ravel(), keep):
        vals = [_get(runs[r], key) for r in names]
        heights = [v if v is not None else 0.0 for v in vals]
        bars = ax.bar(range(len(names)), heights, color=[f"C{i % 10}" for i in range(len(names))])
        for b, v in zip(bars, vals):
            ax.annotate("n/a" if v is None else f"{v:.3g}", (b.get_x() + b.get_width() / 2, b.get_height()),
                        ha="center", va="bottom", fontsize=6, xytext=(0, 1), textcoords="offset points")
        ax.set_xticks(range(len(names)), run_labels(runs), rotation=35, fontsize=6, ha="right")
        ax.set_title(f"{label}  {'↓ lower' if lower else '↑ higher'} is better", fontsize=8)
        ax.tick_params(axis="y", labelsize=6)
        ax.margins(y=0.15)
    missing = not_computed(list(runs.values()))
    if not keep:
        axes.ravel()[0].text(0.5, 0.5, "no computed metric differs between these runs", ha="center", va="center",
                             transform=axes.ravel()[0].transAxes, fontsize=9)
    notes = ([f"identical in every run (not drawn): {', '.join(same)}"] if same else []) + (
        [f"not computed in these runs: {', '.join(missing)}"] if missing else [])
    import textwrap

    text = "\n".join(textwrap.fill(n, width=int(width * 17)) for n in notes)  # ~17 characters an inch at 6 pt
    if notes:
        fig.text(0.01, 0.005, text, fontsize=6, va="bottom")
    fig.tight_layout(rect=(0, min(0.04 * (text.count("\n") + 1), 0.3) if notes else 0.0, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
