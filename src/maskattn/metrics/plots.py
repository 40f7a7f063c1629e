"""A bar chart of several runs' key metrics side by side, like the paper's tables."""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path

__all__ = ["plot_comparison"]

KEYS = [("table2", None, "e_cen_mean"), ("table2", None, "B_static"), ("table2", None, "D_static"),
        ("table3", "footprint", "C_den"), ("table3", "footprint", "C_occ"), ("table3", "footprint", "C_od")]


def plot_comparison(path, runs: dict) -> None:
    """One panel per metric, one bar per run (lower is better except D_static)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(KEYS), figsize=(2.6 * len(KEYS), 2.8))
    names = list(runs)
    for ax, (table, mask, key) in zip(axes, KEYS):
        vals = []
        for n in names:
            src = runs[n][table] if mask is None else runs[n][table].get(mask, {})
            vals.append(src.get(key, np.nan))
        ax.bar(range(len(names)), vals, color=[f"C{i}" for i in range(len(names))])
        ax.set_xticks(range(len(names)), names, rotation=35, fontsize=7, ha="right")
        ax.set_title(key + (f" ({mask})" if mask else ""), fontsize=8)
        ax.tick_params(axis="y", labelsize=6)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
