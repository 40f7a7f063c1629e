"""``maskattn`` on the command line: synth, prior, reconstruct, eval, compare.

    maskattn synth --out data/synth
    maskattn prior --instances data/synth/instances --hands hand --onsets data/synth/onsets.json --out data/prior
    maskattn reconstruct --frames data/synth/frames --masks data/prior/cumulative --model simulated --out runs/cum
    maskattn eval runs/cum --masks-instant data/prior/instantaneous --masks-footprint data/prior/footprint
    maskattn compare runs/none runs/cum --out runs/compare.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["main"]


def _progress(desc):
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return lambda it: tqdm(it, desc=desc, leave=False)


def cmd_synth(args) -> None:
    from maskattn.testing import synthetic_sequence
    from maskattn.testing.synthetic_io import write_synthetic

    seq = synthetic_sequence(args.frames, tuple(args.size), seed=args.seed, motion=args.motion, fps=args.fps)
    write_synthetic(seq, args.out, overwrite=args.overwrite)
    print(f"wrote {seq.num_frames} frames of {args.size[0]}×{args.size[1]} ({args.motion}) with ground truth to {args.out}")


def _load_onsets(path, names, fps):
    from maskattn.prior import onsets_from_spo

    data = json.loads(Path(path).read_text())
    if isinstance(data, list):  # S-P-O clip predictions
        units = "seconds" if fps else "frames"
        return onsets_from_spo(data, names, fps=fps, units=units)
    if not isinstance(data, dict):
        raise MaskAttnError("onsets JSON as {track_id: onset | [[start, end], …]} or a list of S-P-O clips",
                            got=type(data).__name__)
    return {int(k): v for k, v in data.items()}


def cmd_prior(args) -> None:
    from maskattn.prior import dynamic_prior, evaluation_masks
    from maskattn.prior.io import read_instances, write_prior_pngs, write_prior_safetensors
    from maskattn.prior.sheet import contact_sheet

    names = {}
    names_file = Path(args.names) if args.names else Path(args.instances).parent / "names.json"
    if names_file.exists():
        names = {int(k): v for k, v in json.loads(names_file.read_text()).items()}
    inst = read_instances(args.instances, names)
    hands = inst.resolve([h.strip() for h in args.hands.split(",") if h.strip()])
    onsets = _load_onsets(args.onsets, inst.names, args.fps)
    near = None
    if args.near_hand:
        r, tau = (float(v) for v in args.near_hand.split(","))
        near = (r, tau)
    out = Path(args.out)
    D = dynamic_prior(inst, hands, onsets, mode=args.mode, near_hand=near, progress=_progress("prior"))
    write_prior_pngs(D, out / args.mode, overwrite=args.overwrite)
    write_prior_safetensors(D, out / f"{args.mode}.safetensors")
    has_windows = all(not isinstance(v, int) for v in onsets.values())
    if has_windows:
        for name, m in evaluation_masks(inst, hands, onsets).items():
            write_prior_pngs(m, out / name, overwrite=args.overwrite)
    frames = None
    if args.frames:
        from maskattn.recon.frames import FrameSource

        src = FrameSource(args.frames)
        picks = range(len(src))
        frames = src.stack(picks) if len(src) == len(D) else None
    contact_sheet(out / f"{args.mode}_sheet.png", D, frames)
    print(f"prior ({args.mode}): {len(D)} frames, {100 * D.mean():.1f}% dynamic; hands {sorted(hands)}; wrote {out}")
    if not has_windows:
        print("evaluation masks need interaction windows (start, end); only onsets were given, so none were written")


def _masks_from(path, n):
    from maskattn.prior.io import read_prior_pngs, read_prior_safetensors

    p = Path(path)
    m = read_prior_safetensors(p) if p.suffix == ".safetensors" else read_prior_pngs(p)
    if len(m) != n:
        raise MaskAttnError(f"{n} masks, one per frame", got=f"{len(m)} in {path}")
    return m


def cmd_reconstruct(args) -> None:
    from maskattn.recon.frames import FrameSource
    from maskattn.recon.pipeline import run_pipeline
    from maskattn.recon.reconstructors import SimulatedReconstructor, StandinReconstructor

    src = FrameSource(args.frames)
    gt = None
    if args.model == "simulated":
        from maskattn.testing.synthetic_io import read_synthetic

        synth = Path(args.synthetic) if args.synthetic else Path(args.frames).parent
        seq = read_synthetic(synth)
        recon = SimulatedReconstructor(seq, noise=args.noise, outlier_fraction=args.outliers, seed=args.seed)
        gt = seq.cam2world
    elif args.model == "standin":
        recon = StandinReconstructor()
    else:
        try:
            from mapanything.models import MapAnything  # noqa: F401
        except ImportError as err:
            raise MaskAttnError("the mapanything package for --model mapanything", got="not importable",
                                fix="install MapAnything from its repository and its weights; see README") from err
        from maskattn.recon.reconstructors import MapAnythingReconstructor

        recon = MapAnythingReconstructor(MapAnything.from_pretrained(args.checkpoint).eval())
    if args.gt:
        from maskattn.recon.export import read_tum

        gt = read_tum(args.gt)[1]
    masks = _masks_from(args.masks, len(src)) if args.masks else None
    res = run_pipeline(recon, src, chunk=args.chunk, overlap=args.overlap, stride=args.stride, variant=args.variant,
                       masks=masks, stitch_method=args.stitch, out_dir=args.out, gt=gt, fps=args.fps,
                       resume=not args.no_resume)
    if gt is not None:
        from maskattn.metrics import ate
        from maskattn.recon.export import write_json

        res.summary["ate_sim3"] = ate(res.stitched.cam2world, np.asarray(gt)[res.stitched.frames], "sim3")
        write_json(Path(args.out) / "summary.json", res.summary)
    tr = res.stitched.transitions
    print(f"{res.summary['num_chunks']} chunks, {len(res.stitched.frames)} frames, {len(res.fusion)} fused points → {args.out}")
    if tr:
        print(f"overlap centre RMSE before → after: {np.mean([t.rmse_before for t in tr]):.4g} → "
              f"{np.mean([t.rmse_after for t in tr]):.4g}; degenerate transitions: {sum(t.degenerate for t in tr)}")
    if "ate_sim3" in res.summary:
        print(f"ATE (Sim(3)-aligned) RMSE: {res.summary['ate_sim3']['rmse']:.4g}")


def cmd_eval(args) -> None:
    from maskattn.metrics import format_tables
    from maskattn.metrics.run import evaluate_run

    if args.max_points < 1:
        raise MaskAttnError("--max-points >= 1 (points per chunk cloud for (A) and (C))", got=str(args.max_points),
                            fix="pass a positive number, e.g. --max-points 100000")
    if not (args.tau > 0 and np.isfinite(args.tau)):
        raise MaskAttnError("--tau > 0 (a distance in ground-truth units)", got=str(args.tau))
    run = Path(args.run)
    from maskattn.metrics.run import _summary

    n = _summary(run)["num_frames"]
    inst = _masks_from(args.masks_instant, n) if args.masks_instant else None
    foot = _masks_from(args.masks_footprint, n) if args.masks_footprint else None
    gt = None
    if args.gt:
        from maskattn.recon.export import read_tum

        gt = read_tum(args.gt)[1]
        if len(gt) < n:
            raise MaskAttnError(f"a ground-truth pose for each of the run's {n} frames", got=f"{len(gt)} in {args.gt}",
                                fix="pass the ground-truth trajectory of the whole video")
    m = evaluate_run(run, instantaneous=inst, footprint=foot, gt_poses=gt, synthetic=args.synthetic, tau=args.tau,
                     max_points=args.max_points, units=args.units, rho_eps_mode=args.rho_eps,
                     static_from=args.static_from, show_frames=args.show, progress=_progress("metrics"))
    print(format_tables({run.name: m}))
    if m["stitch"]["flagged"]:
        print(f"doubtful stitch transitions (see summary.json): {m['stitch']['flagged']}")
    print(f"wrote {run / 'metrics.json'} and {run / 'reprojection.png'}")


def cmd_compare(args) -> None:
    from maskattn.atomic import atomic_path
    from maskattn.metrics import format_tables
    from maskattn.metrics.run import load_metrics, run_names
    from maskattn.recon.export import write_json

    out = Path(args.out) if args.out else None
    if out is not None and (out.is_dir() or args.out.endswith(("/", "\\"))):
        raise MaskAttnError("--out a file name for the markdown (e.g. runs/compare.md)", got=f"{args.out} (a folder)",
                            fix=f"pass {out / 'compare.md'}")
    names = run_names(args.runs)
    runs = {name: load_metrics(path) for name, path in zip(names, args.runs)}
    md = format_tables(runs) + "\n\n" + _provenance_table(runs)
    print(md)
    if out is not None:
        with atomic_path(out) as tmp:
            tmp.write_text(md + "\n")
        write_json(out.with_suffix(".json"), {"runs": {n: {"provenance": m.get("provenance"), "stitch": m.get("stitch"),
                                                            "metrics": m} for n, m in runs.items()}})
        try:
            from maskattn.metrics.plots import plot_comparison

            plot_comparison(out.with_suffix(".png"), runs)
        except ImportError:  # pragma: no cover
            pass
        print(f"wrote {out}, {out.with_suffix('.json')} and {out.with_suffix('.png')}")


def _provenance_table(runs: dict) -> str:
    cols = ("model", "network", "variant", "stitcher", "chunk/overlap/stride", "flagged transitions", "fallbacks")
    lines = ["**Provenance** — what produced each run (from its summary.json) and its stitch flags", "",
             "| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in runs.items():
        p, st = m.get("provenance") or {}, m.get("stitch") or {}
        net = {True: "network", False: "simulator", None: "?"}[p.get("is_network")]
        ckpt = p.get("checkpoint") or (p.get("reconstructor_identity") or {}).get("checkpoint")
        model = str(p.get("reconstructor")) + (f" ({ckpt})" if ckpt else "")
        vals = (model, net, p.get("variant"), p.get("stitcher"), f"{p.get('chunk')}/{p.get('overlap')}/{p.get('stride')}",
                ", ".join(map(str, st.get("flagged") or [])) or "none",
                ", ".join(f"{k}→{v}" for k, v in (st.get("fallbacks") or {}).items()) or "none")
        lines.append(f"| {name} | " + " | ".join(str(v) for v in vals) + " |")
    lines.append("")
    lines.append("Paths: " + "; ".join(f"{n} = {(m.get('provenance') or {}).get('path')}" for n, m in runs.items()))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="maskattn", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic egocentric sequence with ground truth")
    s.add_argument("--out", required=True)
    s.add_argument("--frames", type=int, default=120)
    s.add_argument("--size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--motion", default="mixed", choices=("walk", "rotate", "mixed"))
    s.add_argument("--fps", type=float, default=30.0)
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("prior", help="build the dynamic prior D_t and the evaluation masks")
    s.add_argument("--instances", required=True, help="DAVIS palette PNGs, per-object folders, SAM3 npz/safetensors or COCO RLE json")
    s.add_argument("--hands", required=True, help="hand track ids or category names, comma separated")
    s.add_argument("--onsets", required=True, help="JSON {track: onset | [[start, end], …]} or a list of S-P-O clips")
    s.add_argument("--mode", default="cumulative", choices=("cumulative", "dynamic", "all", "hands"))
    s.add_argument("--near-hand", help="R,TAU: keep an active object only if TAU of it lies within R pixels of a hand")
    s.add_argument("--names", help="JSON {track_id: name} (default: names.json beside the instances)")
    s.add_argument("--fps", type=float, help="frame rate, when S-P-O clip times are in seconds")
    s.add_argument("--frames", help="frames folder, for the contact sheet")
    s.add_argument("--out", required=True)
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_prior)

    s = sub.add_parser("reconstruct", help="chunked reconstruction under the masks, stitching, fusion")
    s.add_argument("--frames", required=True, help="a folder of frames or a video file")
    s.add_argument("--masks", help="the prior for the variant: a folder of 0/255 PNGs or a .safetensors stack")
    s.add_argument("--model", default="simulated", choices=("standin", "simulated", "mapanything"))
    s.add_argument("--checkpoint", default="facebook/map-anything", help="MapAnything checkpoint (model=mapanything)")
    s.add_argument("--synthetic", help="the `maskattn synth` folder (model=simulated; default: the frames' parent)")
    s.add_argument("--chunk", type=int, default=180)
    s.add_argument("--overlap", type=int, default=90)
    s.add_argument("--stride", type=int, default=1)
    s.add_argument("--variant", default="cumulative", choices=("none", "blackout", "dynamic", "cumulative"))
    s.add_argument("--stitch", default="dense", choices=("centers", "dense", "graph"))
    s.add_argument("--gt", help="ground-truth TUM trajectory")
    s.add_argument("--fps", type=float, default=30.0)
    s.add_argument("--noise", type=float, default=0.5, help="simulator noise (model=simulated)")
    s.add_argument("--outliers", type=float, default=0.0, help="simulator outlier-frame fraction")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-resume", action="store_true", help="recompute chunks already saved in --out")
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_reconstruct)

    s = sub.add_parser("eval", help="the paper's metrics for one run (Tables 2 and 3), ATE / RPE, fused map vs truth",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("run", help="a run folder written by `maskattn reconstruct`")
    s.add_argument("--masks-instant", help="instantaneous evaluation masks (folder of PNGs or .safetensors)")
    s.add_argument("--masks-footprint", help="footprint evaluation masks")
    s.add_argument("--gt", help="ground-truth TUM trajectory of the whole video (ATE / RPE)")
    s.add_argument("--synthetic", help="the `maskattn synth` folder: true poses and static geometry (fused-map scores)")
    s.add_argument("--tau", type=float, default=0.05, help="fused-map threshold τ (ground-truth units)")
    s.add_argument("--max-points", type=int, default=100000, help="per-chunk cloud subsample for (A) and (C)")
    s.add_argument("--units", default="chunk", choices=("chunk", "global"),
                   help="e_cen and B: chunk c's units (the paper) or the stitched frame's")
    s.add_argument("--rho-eps", default="absolute", choices=("absolute", "relative"),
                   help="ρ's ε = 0.05: absolute (the paper) or × the chunk's median depth")
    s.add_argument("--static-from", default="footprint", choices=("footprint", "instantaneous"),
                   help="the evaluation mask that defines static pixels for B_static / D_static")
    s.add_argument("--show", type=int, nargs="+", metavar="FRAME", help="frames of reprojection.png (none given: 3 spread over the run)")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("compare", help="several evaluated runs side by side (markdown + JSON + PNG)")
    s.add_argument("runs", nargs="+", help="run folders, each evaluated with `maskattn eval`")
    s.add_argument("--out", help="write the markdown to this file (and .json / .png beside it)")
    s.set_defaults(func=cmd_compare)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except MaskAttnError as err:
        print(f"maskattn {args.command}: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
