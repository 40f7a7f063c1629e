"""``maskattn eval``: a run folder's metrics against the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.cli.args import _progress
from maskattn.cli.reconstruct import _masks_from


def cmd_eval(args) -> None:
    from maskattn.metrics import format_tables
    from maskattn.metrics.run import evaluate_run

    if args.max_chunk_points < 1:
        raise MaskAttnError("--max-chunk-points >= 1 (points per chunk cloud for (A) and (C))",
                            got=str(args.max_chunk_points), fix="pass a positive number, e.g. --max-chunk-points 100000")
    if not (args.tau > 0 and np.isfinite(args.tau)):
        raise MaskAttnError("--tau > 0 (a distance in ground-truth units)", got=str(args.tau))
    run = Path(args.run)
    from maskattn.metrics.run import _summary

    n = _summary(run)["num_frames"]
    inst = _masks_from(args.masks_instant, n) if args.masks_instant else None
    foot = _masks_from(args.masks_footprint, n) if args.masks_footprint else None
    gt = None
    if args.gt:
        from maskattn.io.tum import read_tum

        gt = read_tum(args.gt)[1]
        if len(gt) < n:
            raise MaskAttnError(f"a ground-truth pose for each of the run's {n} frames", got=f"{len(gt)} in {args.gt}",
                                fix="pass the ground-truth trajectory of the whole video")
    m = evaluate_run(run, instantaneous=inst, footprint=foot, gt_poses=gt, synthetic=args.synthetic, tau=args.tau,
                     max_points=args.max_chunk_points, units=args.units, rho_eps_mode=args.rho_eps,
                     static_from=args.static_from, show_frames=args.show, progress=_progress("metrics"),
                     loops=_progress)  # every long loop with its bar and ETA, the fused map's included
    print(format_tables({run.name: m}))
    if m["stitch"]["flagged"]:
        print(f"flagged transitions: {m['stitch']['flagged']}; degenerate {m['stitch']['degenerate']} "
              "(see summary.json)")
    print(f"wrote {run / 'metrics.json'} and {run / 'reprojection.png'}")
