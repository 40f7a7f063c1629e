"""What masking bought, said in one line (issue 38): which metric moved between the unmasked baseline and the
masked runs, from what to what, and through which mechanism.

``maskattn eval`` and ``maskattn compare`` print it under their tables (``compare.md`` ends with it), and
``make demo`` under its steps 4 and 5. The mechanism is read from what the runs record, never assumed:

- the network's raw outputs (the chunk files' depth, confidence, poses and intrinsics) are digested by
  ``evaluate_run`` into ``metrics.json["raw_outputs_sha256"]``: where the baseline's and the masked run's differ,
  masking changed what the network saw — through *attention gating* (``suppression`` gating), with *the heads'
  inputs* too where ``heads`` was on, or through *the masked pixels blanked in the images* (blackout);
- the pipeline's own use of the prior acts on every masked run, network or not: *fusion dropping masked pixels*
  (the fused map: ghost rate, F-score) and *stitching on static pixels* (the poses: ATE, e_cen, B).

Where the digests are equal (the chunk simulator is not a network), the line says that attention played no part;
where one is missing (a metrics.json of an older ``maskattn eval``) it says it cannot tell. Table 3 and D_all are
computed from the raw outputs alone. Runs with random weights get the caveat that their numbers say nothing of
the method; a headline column that is ``–`` in every run gets the flag that fills it.

Example::

    >>> base = {"provenance": {"variant": "none", "is_network": False}, "raw_outputs_sha256": "a",
    ...         "fused_map": {"ghost_rate": 0.081}}
    >>> cum = {"provenance": {"variant": "cumulative", "suppression": "gating", "is_network": False},
    ...        "raw_outputs_sha256": "a", "fused_map": {"ghost_rate": 0.013}}
    >>> print(masking_bought({"none": base, "cum": cum}))  # doctest: +NORMALIZE_WHITESPACE
    What masking bought: ghost rate 0.081 (none) → 0.013 (cum), lower is better, through fusion dropping masked
    pixels; not attention gating: the raw outputs are identical in both runs (the simulator, not a network).
"""

from __future__ import annotations

import numpy as np

__all__ = ["masking_bought"]

# label, path in metrics.json, lower is better, what the pipeline adds to the raw outputs ("fusion" the fused map,
# "stitching" the stitched poses, None: the raw outputs alone), tier. The line names the metric that moved most
# (relative to its baseline value) among the first tier's, else among the second's; a gain before a loss.
HEADLINE = (
    ("ghost rate", ("fused_map", "ghost_rate"), True, "fusion", 1),
    ("F-score", ("fused_map", "f_score"), False, "fusion", 1),
    ("ATE Sim(3)", ("trajectory", "ate_sim3", "rmse"), True, "stitching", 1),
    ("C_den (inst)", ("table3", "instantaneous", "C_den"), True, None, 2),
    ("C_den (foot)", ("table3", "footprint", "C_den"), True, None, 2),
    ("e_cen mean", ("table2", "e_cen_mean"), True, "stitching", 2),
    ("B_static", ("table2", "B_static"), True, "stitching", 2),
    ("D_all", ("table2", "D_all"), False, None, 2),
)
MOVED = 0.01  # a relative change below 1 % is not called a move
_PIPELINE = {"fusion": "fusion dropping masked pixels", "stitching": "stitching on static pixels"}
# the flag of `maskattn eval` that fills a headline column left `–` (the tables' dash lines say why in full)
_FILLS = (("fused_map", ("ghost rate", "F-score"), "--synthetic DIR"),
          ("trajectory", ("ATE Sim(3)",), "--gt FILE or --synthetic DIR"),
          ("table3", ("C_den",), "--prior DIR"))


def _get(m, path):
    for k in path:
        if not isinstance(m, dict) or k not in m:
            return None
        m = m[k]
    ok = isinstance(m, (int, float, np.floating, np.integer)) and not isinstance(m, bool) and np.isfinite(m)
    return m if ok else None


def _fmt(v) -> str:
    return f"{v:.3g}"


def _checkpoint(m: dict):
    p = m.get("provenance") or {}
    return p.get("checkpoint") or (p.get("reconstructor_identity") or {}).get("checkpoint")


def _network(p: dict) -> str:
    """How masking reaches the network in a run with provenance ``p``."""
    if p.get("suppression") == "blackout":
        return "the masked pixels blanked in the images"
    heads = p.get("heads")
    if heads is None:
        heads = (p.get("reconstructor_identity") or {}).get("heads")
    return "attention gating" + (" and the heads' inputs" if heads else "")


def _mechanism(base: dict, masked: dict, adds, where: str = "in both runs") -> str:
    p = masked.get("provenance") or {}
    network = _network(p) if where != "in every run" else "attention gating, the heads' inputs or the blanked pixels"
    a, b = base.get("raw_outputs_sha256"), masked.get("raw_outputs_sha256")
    pipeline = _PIPELINE.get(adds)
    if a is None or b is None:
        unknown = "whether the raw outputs differ is not recorded (`maskattn eval` again records it)"
        return (f"through {pipeline} and perhaps {network}: {unknown}" if pipeline
                else f"through {network}, from the raw outputs ({unknown})")
    if a == b:
        why = f"the raw outputs are identical {where}"
        if p.get("is_network") is False:
            why += " (the simulator, not a network)"
        if pipeline is None:  # computed from the raw outputs alone, yet moved: the evaluation masks must differ
            return f"not through masking: {why}, so the runs were scored against different evaluation masks"
        return f"through {pipeline}; not {network}: {why}"
    if pipeline is None:
        return f"through {network} (the raw outputs differ)"
    return f"through {network} (the raw outputs differ) and {pipeline}"


def _dashes(runs: dict) -> str:
    """Which flag fills the headline columns that are ``–`` in every run, where the runs' ``undefined`` says an input
    was missing (for Table 3: an evaluation mask)."""
    out = []
    for key, labels, flag in _FILLS:
        why = [r for m in runs.values() for k, r in (m.get("undefined") or {}).items()
               if k.split(".")[0] == key or (key == "table3" and "evaluation mask" in str(r))]
        if why and all(not (m.get(key) or {}) for m in runs.values()):
            out.append(f"{' and '.join(labels)} `–`: `maskattn eval` with {flag} fills "
                       f"{'it' if len(labels) == 1 else 'them'}")
    return "; ".join(out)


def masking_bought(runs: dict) -> str:
    """One line for ``{run name: metrics}`` (``evaluate_run``'s dicts or ``metrics.json``, with provenance): the
    metric that moved most between the unmasked baseline and the masked runs, and through which mechanism.

    >>> base = {"provenance": {"variant": "none", "is_network": True}, "raw_outputs_sha256": "a",
    ...         "fused_map": {"ghost_rate": 0.30}}
    >>> same = {"provenance": {"variant": "cumulative", "is_network": True}, "raw_outputs_sha256": "a",
    ...         "fused_map": {"ghost_rate": 0.30}}
    >>> masking_bought({"none": base, "cum": same}).startswith("What masking bought: nothing")
    True
    >>> masking_bought({"cum": same})  # no baseline to compare with
    'What masking bought: not measured — no unmasked baseline among these runs (a `maskattn reconstruct --variant none` run of the same video, evaluated and compared beside them).'
    """
    variant = {n: (m.get("provenance") or {}).get("variant") for n, m in runs.items()}
    base = [n for n, v in variant.items() if v == "none"]
    masked = [n for n, v in variant.items() if v not in ("none", None)]
    if not base or not masked:
        have, fix = (("no unmasked baseline", "a `maskattn reconstruct --variant none` run") if not base else
                     ("no masked run", "a `maskattn reconstruct --masks PRIOR` run"))
        return (f"What masking bought: not measured — {have} among these runs ({fix} of the same video, evaluated "
                "and compared beside them).")
    stitcher = {n: (m.get("provenance") or {}).get("stitcher") for n, m in runs.items()}
    kinds = list(dict.fromkeys(stitcher[n] for n in base if stitcher[n] is not None))
    if len(kinds) > 1:  # a baseline per stitcher (demo --full: centres and dense): a line each, its own runs beside it
        return "\n".join(masking_bought({n: m for n, m in runs.items() if stitcher[n] in (k, None)}) for k in kinds)
    b = base[0]
    other = [n for n in masked if None not in (stitcher[n], stitcher[b]) and stitcher[n] != stitcher[b]]
    masked = [n for n in masked if n not in other]  # a move between stitchers is not masking's
    if not masked:
        return (f"What masking bought: not measured — no masked run stitched as the baseline {b} is "
                f"({stitcher[b]}; add such a run, evaluated and compared beside them).")
    best = None  # (tier, a loss, -relative move, index in HEADLINE, run that moved)
    for i, (label, path, lower, adds, tier) in enumerate(HEADLINE):
        was = _get(runs[b], path)
        now = {n: _get(runs[n], path) for n in masked}
        now = {n: v for n, v in now.items() if v is not None}
        if was is None or not now:
            continue
        # a gain is named before a loss (every masked run's value is in the line either way), a bigger move first
        move = {n: (abs(v - was) / max(abs(was), 1e-12), (v < was) == lower) for n, v in now.items()}
        moved = {n: (not gain, -size) for n, (size, gain) in move.items() if size > MOVED}
        if moved:
            top = min(moved, key=moved.get)
            if best is None or (tier, *moved[top]) < best[:3]:
                best = (tier, *moved[top], i, top)
    dashes = _dashes(runs)
    if best is None:
        shown = [h[0] for h in HEADLINE if _get(runs[b], h[1]) is not None]
        line = (f"What masking bought: nothing measurable — {', '.join(shown) or 'no metric'} within {MOVED:.0%} of "
                f"the baseline ({b}) in every masked run")
    else:
        _, _, _, i, top = best
        label, path, lower, adds, _ = HEADLINE[i]
        to = ", ".join(f"{_fmt(_get(runs[n], path))} ({n})" for n in masked if _get(runs[n], path) is not None)
        was, got = _get(runs[b], path), _get(runs[top], path)
        worse = got > was if lower else got < was
        line = (f"What masking bought: {label} {_fmt(was)} ({b}) → {to}, {'lower' if lower else 'higher'} is better"
                f"{f' (worse in {top})' if worse else ''}, ")
        if len(masked) == 1:
            line += _mechanism(runs[b], runs[top], adds)
        else:
            same = {runs[n].get("raw_outputs_sha256") for n in [b, *masked]}
            where = "in every run" if len(same) == 1 and None not in same else f"in {b} and {top}"
            line += f"in {top} " + _mechanism(runs[b], runs[top], adds, where)
    if dashes:
        line += f"; {dashes}"
    if other:
        line += f"; left out, stitched otherwise than {b}: {', '.join(other)}"
    if any(_checkpoint(runs[n]) == "random-init" for n in [b, *masked]):
        line += " (random weights: the numbers say nothing of the method)"
    return line + "."
