"""Training losses of ``LearnedReconstructor``: scale-invariant depth with confidence, relative pose after scale normalisation.

All terms are invariant to the clip's scale except ``scale``, a weak anchor on the mean log depth:

- ``depth``: per clip, the log-depth residual e = log d̂ − log d minus its mean over the clip's valid
  pixels (a scale-invariant log error), weighted by the predicted confidence c ≥ 1 with the usual
  −α·log c term (VGGT's aleatoric form): mean(c·|e − ē|) − α·mean(log c);
- ``translation``: frame s's position in frame 0's camera, divided by the clip's scale
  (exp of its mean log depth: predicted for the prediction, true for the truth), L1;
- ``rotation``: ‖R̂ − R‖²_F of frame s's rotation relative to frame 0;
- ``focal``: |log f̂ − log f|;
- ``scale``: (mean log d̂ − mean log d)², weight 0.1, so depth keeps the world's units.

Frame 0's pose is the identity by construction, so pose terms run over frames 1…S−1.
"""

from __future__ import annotations

import torch

__all__ = ["WEIGHTS", "relative_poses", "losses"]

WEIGHTS = {"depth": 1.0, "translation": 1.0, "rotation": 1.0, "focal": 0.5, "scale": 0.1}
ALPHA = 0.2


def relative_poses(cam2world: torch.Tensor) -> torch.Tensor:
    """(B, S, 4, 4) cam2world → the same poses in frame 0's camera: inv(T₀)·T_s."""
    return torch.linalg.inv(cam2world[:, :1]) @ cam2world


def losses(out: dict, depth: torch.Tensor, cam2world: torch.Tensor, focal: torch.Tensor, direction: float = 0.0) -> dict:
    """{term: scalar tensor} and ``"total"`` (the weighted sum) for one batch.

    ``direction`` > 0 adds a term ``"direction"``, 1 − cos between the predicted and true translation of
    each frame 1…S−1 that moves (unit vectors: the magnitude-dominated L1 cannot settle for the mean
    direction), with that weight; 0 (the default) leaves the terms and total of earlier runs unchanged.

    ``depth`` (B, S, H, W) true z-depth (non-finite = no surface), ``cam2world`` (B, S, 4, 4), ``focal`` (B,) pixels.
    """
    valid = torch.isfinite(depth) & (depth > 0)
    n = valid.flatten(1).sum(1).clamp(min=1)
    log_gt = torch.where(valid, depth, torch.ones_like(depth)).log()
    log_pred = out["depth"].log()
    e = torch.where(valid, log_pred - log_gt, torch.zeros_like(log_gt))
    mean_e = e.flatten(1).sum(1) / n
    r = (e - mean_e[:, None, None, None]).abs()
    conf = out["depth_conf"]
    depth_term = ((conf * r - ALPHA * conf.log()) * valid).flatten(1).sum(1) / n
    mean_log_gt = (log_gt * valid).flatten(1).sum(1) / n
    mean_log_pred = (log_pred * valid).flatten(1).sum(1) / n
    rel_gt = relative_poses(cam2world.to(out["cam2world"].dtype))
    pred = out["cam2world"]  # already relative to frame 0
    t_gt = rel_gt[:, 1:, :3, 3] / mean_log_gt.exp()[:, None, None]
    t_pred = pred[:, 1:, :3, 3] / mean_log_pred.exp()[:, None, None]
    terms = {
        "depth": depth_term.mean(),
        "translation": (t_pred - t_gt).abs().sum(-1).mean(),
        "rotation": ((pred[:, 1:, :3, :3] - rel_gt[:, 1:, :3, :3]) ** 2).sum((-1, -2)).mean(),
        "focal": (out["focal"].log() - focal.log()[:, None]).abs().mean(),
        "scale": ((mean_log_pred - mean_log_gt) ** 2).mean(),
    }
    terms["total"] = sum(WEIGHTS[k] * v for k, v in terms.items())
    if direction:
        moves = (t_gt.norm(dim=-1) > 1e-6).to(t_gt.dtype)
        cos = torch.nn.functional.cosine_similarity(t_pred, t_gt, dim=-1, eps=1e-8)
        terms["direction"] = ((1 - cos) * moves).sum() / moves.sum().clamp(min=1)
        terms["total"] = terms["total"] + direction * terms["direction"]
    return terms
