"""All of Sec. 4.2 for one run, and the paper's two tables as markdown.

Table 2 (stitching and completeness): e_cen mean / median, B_all, B_static, D_all, D_static, s̄ — static
regions from the *footprint* mask unless told otherwise (the paper's default). Table 3 (contamination):
C_den, C_occ, C_od under both evaluation masks, with each mask's coverage.

Example::

    >>> from maskattn.testing import synthetic_sequence, simulate_chunk_outputs
    >>> from maskattn.recon import plan_chunks, stitch
    >>> seq = synthetic_sequence(20, (24, 32), motion="walk")
    >>> outs, _ = simulate_chunk_outputs(seq, plan_chunks(20, 10, 5))
    >>> m = evaluate(outs, stitch(outs).sims, instantaneous=seq.dynamic(), footprint=seq.dynamic())
    >>> sorted(m["table2"])[:3]
    ['B_all', 'B_static', 'D_all']
"""

from __future__ import annotations

import numpy as np

from maskattn.metrics.contamination import contamination, multi_surface_ratio
from maskattn.metrics.coverage import depth_coverage
from maskattn.metrics.overlap import centre_residuals, geometry_consistency, scale_stability

__all__ = ["evaluate", "format_tables", "TABLE2", "TABLE3"]

TABLE2 = ("e_cen_mean", "e_cen_median", "B_all", "B_static", "D_all", "D_static", "s_mean", "mask_coverage")
TABLE3 = ("C_den", "C_occ", "C_od", "naive_fraction", "coverage")


def evaluate(outputs, sims, *, instantaneous=None, footprint=None, static_from: str = "footprint", gt=None,
             frames=None, cam2world=None, rho: bool = True, max_points: int = 100000, progress=None) -> dict:
    """Every metric of one run. ``gt`` (N, 4, 4) with the stitched ``frames`` / ``cam2world`` adds ATE / RPE.
    ``progress``: an optional wrapper (e.g. tqdm) around the metric steps."""
    static_masks = footprint if static_from == "footprint" else instantaneous
    steps = [("E", lambda: centre_residuals(outputs, sims)),
             ("B", lambda: geometry_consistency(outputs, sims, static_masks)),
             ("D", lambda: depth_coverage(outputs, static_masks))]
    for name, masks in (("instantaneous", instantaneous), ("footprint", footprint)):
        if masks is not None:
            steps.append((f"C {name}", lambda m=masks: contamination(outputs, m, max_points=max_points)))
            if rho:
                steps.append((f"A {name}", lambda m=masks: multi_surface_ratio(outputs, m, max_points=max_points)))
    got = {name: fn() for name, fn in (steps if progress is None else progress(steps))}
    e, b, d = got["E"], got["B"], got["D"]
    table2 = {"e_cen_mean": e["mean"], "e_cen_median": e["median"], "B_all": b["B_all"],
              "B_static": b.get("B_static", float("nan")), "D_all": d["D_all"],
              "D_static": d.get("D_static", float("nan")), "D_dyn": d.get("D_dyn", float("nan")),
              "s_mean": scale_stability(sims), "static_from": static_from,
              "mask_coverage": (float(np.mean([np.asarray(static_masks[int(f)]).mean() for o in outputs for f in o.frames]))
                                if static_masks is not None else float("nan"))}
    table3 = {name: {**got[f"C {name}"], **got.get(f"A {name}", {})}
              for name in ("instantaneous", "footprint") if f"C {name}" in got}
    result = {"table2": table2, "table3": table3, "e_cen_per_transition": e["per_transition"]}
    if gt is not None and frames is not None and cam2world is not None:
        from maskattn.metrics.trajectory import ate, rpe

        g = np.asarray(gt)[np.asarray(frames)]
        result["trajectory"] = {"ate_sim3": ate(cam2world, g, "sim3"), "ate_se3": ate(cam2world, g, "se3"),
                                "rpe": rpe(cam2world, g, 1, "sim3")}
    return result


def _fmt(v) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.4g}"


def format_tables(runs: dict) -> str:
    """Markdown for {run name: evaluate(...)}: Table 2 then Table 3 (both masks), one row per run."""
    lines = ["**Table 2** — stitching and completeness (static = outside the "
             f"{next(iter(runs.values()))['table2']['static_from']} mask; mask_coverage = share of pixels it covers)", "",
             "| run | " + " | ".join(TABLE2) + " |", "|---" * (len(TABLE2) + 1) + "|"]
    for name, m in runs.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(m["table2"].get(k)) for k in TABLE2) + " |")
    lines += ["", "**Table 3** — dynamic contamination (lower is better; coverage = share of pixels the mask calls dynamic)", ""]
    cols = [f"{k} ({mask[:4]})" for mask in ("instantaneous", "footprint") for k in TABLE3]
    lines += ["| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in runs.items():
        vals = [m["table3"].get(mask, {}).get(k) for mask in ("instantaneous", "footprint") for k in TABLE3]
        lines.append(f"| {name} | " + " | ".join(_fmt(v) for v in vals) + " |")
    return "\n".join(lines)
