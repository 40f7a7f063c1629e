"""Held-out quality of ``LearnedReconstructor`` weights: ``python -m maskattn.models.evaluate --weights FILE``.

Clips ``static_clip((HELD_OUT, i))`` for i < ``--clips`` (a seed stream no training run draws from,
``maskattn.models.data``), per path kind and over all:

- ``AbsRel``: mean |s·d̂ − d| / d over every valid pixel of a clip, s = median(d) / median(d̂) over the clip
  (per-clip median scaling), then averaged over clips; ``δ<1.25``: the share of pixels within 25 %;
- ``ATE %``: on walk clips (the only ones with a path), the RMSE of the camera centres after Sim(3)
  alignment (``maskattn.metrics.trajectory.ate``) as a percentage of the true path length;
- ``rot°``: mean angle of each frame's rotation relative to frame 0 against the truth, beside
  ``rot° no rotation``: the same error of predicting the identity (the true rotation's mean angle),
  the floor a network has to beat to show it estimates rotation at all;
- ``focal %``: mean |f̂ − f| / f;
- and the same AbsRel for a *constant-depth* predictor (every pixel the clip's median), the floor a
  network has to beat to show it learned any geometry.

Example::

    >>> from maskattn.models import LearnedReconstructor
    >>> rows = evaluate(LearnedReconstructor(), clips=2, frames=3)
    >>> sorted(rows["all"])
    ['abs_rel', 'abs_rel_constant', 'ate_pct', 'clips', 'delta125', 'focal_pct', 'rot_deg', 'rot_deg_identity']
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from maskattn.errors import MaskAttnError
from maskattn.metrics.trajectory import ate
from maskattn.models.data import HELD_OUT, to_tensors
from maskattn.testing.worlds import PATHS, static_clip

__all__ = ["evaluate", "format_table", "clip_scores"]


def clip_scores(out: dict, clip) -> dict:
    """Scores of one clip's network output (batch of one) against its truth."""
    pred = out["depth"][0].double().numpy()
    gt = clip.depth.astype(np.float64)
    valid = np.isfinite(gt) & (gt > 0)
    s = np.median(gt[valid]) / np.median(pred[valid])
    rel = np.abs(s * pred[valid] - gt[valid]) / gt[valid]
    ratio = np.maximum(s * pred[valid] / gt[valid], gt[valid] / (s * pred[valid]))
    constant = np.abs(np.median(gt[valid]) - gt[valid]) / gt[valid]
    cam = out["cam2world"][0].double().numpy()
    gt_rel = np.linalg.inv(clip.cam2world[0]) @ clip.cam2world
    cos = (np.einsum("sij,sij->s", cam[:, :3, :3], gt_rel[:, :3, :3]) - 1) / 2
    rot = np.degrees(np.arccos(np.clip(cos, -1, 1)))[1:]
    still = np.degrees(np.arccos(np.clip((np.trace(gt_rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))[1:]
    scores = {"abs_rel": float(rel.mean()), "delta125": float((ratio < 1.25).mean()),
              "abs_rel_constant": float(constant.mean()), "rot_deg": float(rot.mean()),
              "rot_deg_identity": float(still.mean()),
              "focal_pct": float(100 * np.mean(np.abs(out["focal"][0].double().numpy() - clip.intrinsics[0, 0]))
                                 / clip.intrinsics[0, 0])}
    length = float(np.linalg.norm(np.diff(gt_rel[:, :3, 3], axis=0), axis=1).sum())
    if clip.motion == "walk" and length > 0 and len(cam) >= 3:  # a Sim(3) needs 3 centres: 2-frame clips have no ATE
        scores["ate_pct"] = 100 * ate(cam, gt_rel, align="sim3")["rmse"] / length
    return scores


def evaluate(model, *, clips: int = 48, frames: int = 4, size=(48, 64), first: int = 0) -> dict:
    """{path kind or "all": {score: mean over its clips, "clips": n}} for held-out clips first … first + clips − 1."""
    if clips < 1:
        raise MaskAttnError("clips ≥ 1", got=repr(clips))
    per: dict = {}
    model.eval()
    with torch.no_grad():
        for i in range(first, first + clips):
            clip = static_clip((HELD_OUT, i), frames, size)
            images = to_tensors([clip])[0]
            per.setdefault(clip.motion, []).append(clip_scores(model(images), clip))
    rows = {}
    for name, group in [(k, per[k]) for k in PATHS if k in per] + [("all", [s for v in per.values() for s in v])]:
        keys = sorted({k for s in group for k in s})
        row = {k: float(np.mean([s[k] for s in group if k in s])) for k in keys}
        row.setdefault("ate_pct", float("nan"))
        row["clips"] = len(group)
        rows[name] = row
    return rows


def format_table(rows: dict) -> str:
    """A Markdown table of ``evaluate``'s rows."""
    cols = [("clips", "clips", "{:d}"), ("abs_rel", "AbsRel", "{:.3f}"), ("delta125", "δ<1.25", "{:.3f}"),
            ("ate_pct", "ATE % of path", "{:.2f}"), ("rot_deg", "rot° vs frame 0", "{:.2f}"),
            ("rot_deg_identity", "rot° no rotation", "{:.2f}"),
            ("focal_pct", "focal err %", "{:.1f}"), ("abs_rel_constant", "AbsRel constant-depth", "{:.3f}")]
    lines = ["| paths | " + " | ".join(c[1] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in rows.items():
        cells = ["–" if isinstance(row[k], float) and np.isnan(row[k]) else f.format(row[k]) for k, _, f in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from maskattn.models.checkpoint import load_learned

    p = argparse.ArgumentParser(prog="python -m maskattn.models.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=None, help="weights file (default: the shipped weights, maskattn.models.checkpoint.SHIPPED)")
    p.add_argument("--clips", type=int, default=48)
    p.add_argument("--first", type=int, default=0, help="first held-out clip index")
    p.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    args = p.parse_args(argv)
    try:
        model, record = load_learned(args.weights)
        frames, size = record.get("frames", 4), tuple(record.get("size", (48, 64)))
        rows = evaluate(model, clips=args.clips, frames=frames, size=size, first=args.first)
    except MaskAttnError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(rows, indent=1) if args.json else format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
