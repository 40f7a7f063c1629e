"""One variant of the demo's step 4: the chunk simulator through the real pipeline, evaluated, in its run folder.

A function of its inputs only (the simulator seeds each chunk by its frames), so runs can go to worker
processes in any order and give the same files as one after the other.

Example::

    >>> import tempfile, pathlib
    >>> from maskattn.testing import synthetic_sequence
    >>> seq = synthetic_sequence(24, (24, 32), seed=0, motion="walk")
    >>> m = simulated_run(seq, None, None, pathlib.Path(tempfile.mkdtemp()), variant="none", method="dense",
    ...                   chunk=12, overlap=6, max_points=2000)
    >>> m["fused_points"] > 0, m["flagged_transitions"]
    (True, '0 (0)')
"""

from __future__ import annotations

import warnings
from pathlib import Path

__all__ = ["simulated_run"]


def simulated_run(seq, masks, eval_masks, out_dir: Path, *, variant: str, method: str, chunk: int, overlap: int,
                  max_points: int, noise: float = 0.5, seed: int = 1) -> dict:
    """``run_pipeline`` with ``SimulatedReconstructor(seq, noise, seed)`` into ``out_dir``, then ``evaluate_run``
    against ``eval_masks`` (a dict with ``instantaneous`` / ``footprint``, or None) and the sequence's static
    truth; writes and returns the metrics, with ``fused_points`` and ``flagged_transitions`` ("flagged
    (degenerate)") added."""
    from maskattn.io.jsonfile import write_json
    from maskattn.metrics.run import evaluate_run
    from maskattn.recon.pipeline import run_pipeline
    from maskattn.recon.stitching.sequential import StitchWarning
    from maskattn.testing.simulate import SimulatedReconstructor

    out_dir = Path(out_dir)
    with warnings.catch_warnings(record=True) as doubts:  # each doubtful transition: listed in the demo's table
        warnings.simplefilter("always", StitchWarning)
        run = run_pipeline(SimulatedReconstructor(seq, noise=noise, seed=seed), seq.rgb, chunk=chunk, overlap=overlap,
                           variant=variant, masks=masks, stitch_method=method, out_dir=out_dir, gt=seq.cam2world,
                           fps=seq.fps, progress=False, resume=False)
    for w in doubts:
        if not issubclass(w.category, StitchWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    ev = eval_masks or {}
    m = evaluate_run(out_dir, instantaneous=ev.get("instantaneous"), footprint=ev.get("footprint"), synthetic=seq,
                     max_points=max_points)
    m["fused_points"] = len(run.fusion)
    tr = run.stitched.transitions
    m["flagged_transitions"] = f"{sum(bool(t.flags) for t in tr)} ({sum(t.degenerate for t in tr)})"
    write_json(out_dir / "metrics.json", m)
    return m
