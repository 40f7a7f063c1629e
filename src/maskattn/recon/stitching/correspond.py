"""What stitching and the pose graph share: same-pixel correspondences, robust weights, and the noise-aware
conditioning test that says whether a set of correspondences can fix a Sim(3) at all.

A Sim(3) fitted to points that are (near-)coincident or (near-)collinear leaves a rotation (about their
line) or everything but the translation undetermined. "Near" must be read against the *noise*, not against
a fixed fraction: the spread along the second principal axis σ₂ has to stand well above the residual the
fit leaves behind, or the fitted rotation about the first axis is noise. ``conditioning`` flags a set when

- fewer than ``min_points`` correspondences (the residual is then no estimate of the noise), or
- σ₁ < 1 % of the viewing distance (coincident: standstill or pure rotation for camera centres), or
- σ₂ < max(2 % of σ₁, ``noise_factor`` × the post-alignment RMS residual) (collinear for this noise level).

σ_k are the singular values of the centred set divided by √N (RMS spread along each principal axis).

Example::

    >>> import numpy as np
    >>> line = np.c_[np.linspace(0, 1, 30), np.zeros(30), np.zeros(30)]
    >>> noisy = line + np.random.default_rng(0).normal(scale=0.01, size=line.shape)
    >>> conditioning(noisy, residual=0.01, view=2.0).doubtful      # σ₂ ≈ 0.01: collinear at this noise
    True
    >>> square = np.random.default_rng(1).uniform(size=(30, 3))
    >>> conditioning(square, residual=0.01, view=2.0).doubtful
    False
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.recon.stitching.sim3 import singular_values
from maskattn.recon.types import ChunkOutput

__all__ = ["correspondences", "robust_weights", "conditioning", "Conditioning", "index_of", "NOISE_FACTOR",
           "MIN_POINTS"]

NOISE_FACTOR = 5.0
MIN_POINTS = 50


@dataclass
class Conditioning:
    doubtful: bool
    reason: str
    singular_values: list


def conditioning(points, residual: float, view: float, *, noise_factor: float = NOISE_FACTOR,
                 min_points: int = 3) -> Conditioning:
    """Can ``points`` (N, 3) with post-fit RMS ``residual`` fix a Sim(3)? ``view``: the viewing distance (scale)."""
    P = np.asarray(points, float)
    sv = singular_values(P) if len(P) else np.zeros(3)
    if len(P) < min_points:
        return Conditioning(True, f"only {len(P)} correspondences (need {min_points} for a noise estimate)", sv.tolist())
    if sv[0] < 1e-2 * view:
        return Conditioning(True, f"(near-)coincident: spread {sv[0]:.3g} < 1% of the viewing distance {view:.3g} "
                                  "(standstill or pure rotation)", sv.tolist())
    floor = max(0.02 * sv[0], noise_factor * residual)
    if sv[1] < floor:
        return Conditioning(True, f"(near-)collinear: second-axis spread {sv[1]:.3g} < {floor:.3g} "
                                  f"(max of 2% of the first, {sv[0]:.3g}, and {noise_factor:g} x the residual "
                                  f"{residual:.3g}); rotation about their line is unconstrained", sv.tolist())
    return Conditioning(False, "", sv.tolist())


def robust_weights(r: np.ndarray, delta: float, kind: str) -> np.ndarray:
    """IRLS weights of residual norms ``r`` for a Huber or Cauchy kernel with threshold ``delta``."""
    if kind == "huber":
        return np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))
    if kind == "cauchy":
        return 1.0 / (1.0 + (r / delta) ** 2)
    raise MaskAttnError('robust kernel "huber" or "cauchy"', got=repr(kind))


def index_of(out: ChunkOutput, frames: np.ndarray) -> np.ndarray:
    return np.searchsorted(out.frames, frames)


def _static_mask(dynamic, frame: int, shape):
    if dynamic is None:
        return np.ones(shape, bool)
    m = dynamic[frame] if not callable(dynamic) else dynamic(frame)
    return ~np.asarray(m, bool)


def correspondences(a: ChunkOutput, b: ChunkOutput, frames, dynamic=None, max_points: int = 20000, seed: int = 0):
    """Same-pixel correspondences of overlap ``frames`` between chunks a and b: (Pa, Pb, weights, frame of each).

    Static pixels only (where ``dynamic`` (N, H, W) is given), valid depth in both, confidence above a tenth
    of the smaller median confidence, weights √(c_a c_b); at most ``max_points``, sampled deterministically.
    """
    ia, ib = index_of(a, frames), index_of(b, frames)
    keep = a.valid()[ia] & b.valid()[ib]
    if dynamic is not None:  # without a prior every pixel is static
        keep &= np.stack([_static_mask(dynamic, f, a.size) for f in frames])
    ca, cb = a.conf[ia], b.conf[ib]
    floor = 0.1 * min(np.median(ca[keep]) if keep.any() else 0, np.median(cb[keep]) if keep.any() else 0)
    keep &= (ca > floor) & (cb > floor)
    f_idx, yy, xx = np.nonzero(keep)
    if len(f_idx) > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(len(f_idx), max_points, replace=False))
        f_idx, yy, xx = f_idx[pick], yy[pick], xx[pick]
    Pa = a.points[ia[f_idx], yy, xx].astype(float)
    Pb = b.points[ib[f_idx], yy, xx].astype(float)
    w = np.sqrt(ca[f_idx, yy, xx] * cb[f_idx, yy, xx]).astype(float)
    return Pa, Pb, w, np.asarray(frames)[f_idx]
