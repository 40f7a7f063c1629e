"""What a block did, per attention module: ``MaskSession.report()`` / ``summary()`` / ``assert_covered()``."""

from __future__ import annotations

from maskattn.errors import MaskAttnError


def rows(session) -> list[dict]:
    """Per attention module: name, role, found (adapter / code / name / type / behaviour), door, calls, passed, layouts,
    masked_fraction, backends, max_masked_weight, unmasked_full_rows."""
    out = []
    for site in session.sites:
        s = session.stats[site.name]
        out.append({"name": site.name, "role": s.role, "found": s.found, "door": s.door, "calls": s.calls,
                    "passed": s.passed, "layouts": sorted(s.layouts), "backends": sorted(s.backends),
                    "masked_fraction": (s.masked / s.keys) if s.keys else 0.0,
                    "max_masked_weight": s.max_masked_weight, "unmasked_full_rows": s.unmasked_full_rows})
    for site in session.plan.sites:
        if session._skipped(site.name):
            out.append({"name": site.name, "role": site.role, "found": "adapter", "door": "skipped by user",
                        "calls": 0, "passed": 0, "layouts": [], "backends": [], "masked_fraction": 0.0,
                        "max_masked_weight": None, "unmasked_full_rows": 0})
    return out


def max_masked_weight(session) -> float | None:
    """The largest attention weight seen on a masked key (needs ``audit=True``; None if none audited)."""
    seen = [s.max_masked_weight for s in session.stats.values() if s.max_masked_weight is not None]
    return max(seen) if seen else None


def assert_covered(session) -> None:
    """Raise ``MaskAttnError`` if an attention module (not skipped) was never called in the block."""
    missing = [site.name for site in session.sites if session.stats[site.name].calls == 0]
    if missing:
        raise MaskAttnError("every attention module of the model to be called and masked",
                            got=f"no masked call of {missing}",
                            fix="run the model inside the block; pass skip=[...] for modules you mean to leave")


def summary(session) -> str:
    """A readable table of ``report()``: full module names; skipped and never-called modules say so."""
    table = rows(session)
    width = max([len("module")] + [len(r["name"]) for r in table])
    lines = [f"{'module':{width}} {'role':7} {'found':9} {'door':16} {'calls':>5} {'masked':>7}  layout"]
    for r in table:
        if r["door"] == "skipped by user":
            lay, masked = "skipped on purpose (skip=)", "-"
        elif r["calls"] == 0:
            lay, masked = "NEVER CALLED in this block", "-"
        else:
            lay, masked = "; ".join(r["layouts"]), f"{100 * r['masked_fraction']:6.1f}%"
        lines.append(f"{r['name']:{width}} {r['role']:7} {r['found']:9} {r['door']:16} {r['calls']:5d} {masked:>7}  {lay}")
    lines.append(f"patch size {session.patch_size} ({session.patch_source}); view order {session.view_order}")
    if session.heads:
        lines.append("heads=True: dynamic patch tokens replaced by their frame's static mean before "
                     + ", ".join(f"{n} ({session.stats_heads.get(n, 0)} inputs)" for n in session.heads.values()))
    return "\n".join(lines)
