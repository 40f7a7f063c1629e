"""``maskattn`` on the command line: synth, segment, prior, reconstruct, eval, compare, view, export, verify.

    maskattn synth --out data/synth
    maskattn segment --frames data/synth/frames --prompts prompts.json --out data/seg --model sam2 --random-init
    maskattn prior --instances data/synth/instances --hands hand --onsets data/synth/onsets.json --out data/prior
    maskattn reconstruct --frames data/synth/frames --masks data/prior/cumulative --model simulated --out runs/cum
    maskattn eval runs/cum --prior data/prior
    maskattn compare runs/none runs/cum --out runs/compare
    maskattn view runs/cum --rrd runs/cum.rrd --masks data/prior/cumulative
    maskattn export runs/cum --glb runs/cum.glb --colmap runs/cum-colmap
    maskattn verify --model da3

One vocabulary: --frames is the video (a folder of frames or a video file), --num-frames a count of frames,
--input-size the network's input size, --out the folder written into, --max-points the fused-map points written.
"""

from __future__ import annotations

import argparse
import sys

from maskattn.errors import MaskAttnError
from maskattn.cli.args import _Deprecated, _MAPANYTHING_HUB
from maskattn.cli.compare import cmd_compare
from maskattn.cli.eval import cmd_eval
from maskattn.cli.export import cmd_export
from maskattn.cli.prior import cmd_prior
from maskattn.cli.reconstruct import cmd_reconstruct
from maskattn.cli.segment import cmd_segment
from maskattn.cli.synth import cmd_synth
from maskattn.cli.verify import cmd_verify
from maskattn.cli.view import cmd_view

__all__ = ["main"]


class _Help(argparse.RawDescriptionHelpFormatter):
    """The module docstring as written, and each option's default after its help text (unless it says its own)."""

    def _get_help_string(self, action):
        text = action.help or ""
        shown = action.default is not None and action.default is not False and action.default != argparse.SUPPRESS
        if "default" not in text and shown and action.option_strings:
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    from maskattn import __version__

    import re

    text = re.sub(r"``(.+?)``", r"\1", __doc__)  # the docstring's reST literals, as plain text in a terminal
    p = argparse.ArgumentParser(prog="maskattn", description=text, formatter_class=_Help)
    p.add_argument("--version", action="version", version=f"maskattn {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def cmd(name, help):
        from maskattn.quiet import VERBOSE_HELP

        parser = sub.add_parser(name, help=help, description=help, formatter_class=_Help)
        parser.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)  # every command, one spelling
        return parser

    s = cmd("synth", "write a synthetic egocentric sequence with ground truth")
    s.add_argument("--out", required=True, help="the folder to write (frames/, instances/, names.json, onsets.json, …)")
    s.add_argument("--num-frames", type=int, default=120, help="number of frames (was --frames, deprecated)")
    s.add_argument("--frames", dest="num_frames", type=int, action=_Deprecated, new="--num-frames")
    s.add_argument("--size", type=int, nargs=2, default=(128, 128), metavar=("H", "W"), help="frame height and width")
    s.add_argument("--seed", type=int, default=0, help="random seed of the scene and motion")
    s.add_argument("--motion", default="mixed", choices=("walk", "rotate", "mixed"), help="camera motion")
    s.add_argument("--fps", type=float, default=30.0, help="frame rate (> 0) of the trajectory timestamps")
    s.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out")
    s.set_defaults(func=cmd_synth)

    s = cmd("prior", "build the dynamic prior D_t and the evaluation masks")
    s.add_argument("--instances", required=True, help="DAVIS palette PNGs, per-object folders, SAM3 npz/safetensors or "
                   "COCO RLE json; per-frame files are indexed by the number their names end in, 0, 1, … without gaps")
    s.add_argument("--hands", required=True, help="hand track ids or names, comma separated; a name matches tracks whose "
                   "name contains it as whole words ('hand' matches 'left hand' and 'hand_2', not 'handle')")
    s.add_argument("--onsets", required=True, help="JSON {track id or name: onset frame | [[start, end], …]} (inclusive "
                   "frames), or a list of S-P-O clips {start, end, predicate, object}")
    s.add_argument("--mode", default="cumulative", choices=("cumulative", "dynamic", "all", "hands"),
                   help="when an object counts as dynamic: from its onset on, inside its windows, always, or never")
    s.add_argument("--near-hand", metavar="R,TAU", help="keep an active object only if TAU (0..1) of it lies within R pixels "
                   "of a hand (default: no filter)")
    s.add_argument("--names", help="JSON {track_id: name} (default: names.json beside the instances, if any)")
    s.add_argument("--fps", type=float, help="frame rate (> 0), when S-P-O clip times are in seconds (default: times are "
                   "integer frames)")
    s.add_argument("--frames", help="the video's frames folder: checked to name the same frames as the instances, and "
                   "shown in the contact sheet (default: no check, sheet without frames)")
    s.add_argument("--out", required=True, help="the folder to write <mode>/, <mode>.safetensors, <mode>_sheet.png, "
                   "the footprint evaluation mask footprint/ and, where every object's onset is windows [[start, end]], "
                   "the instantaneous one instantaneous/ into (one mode per --out; `maskattn eval --prior OUT` reads them)")
    s.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier prior in --out, every "
                   "mode's (modes never mix in one --out)")
    s.set_defaults(func=cmd_prior)

    s = cmd("reconstruct", "chunked reconstruction under the masks, stitching, fusion")
    s.add_argument("--frames", help="a folder of frames (indexed by the number their names end in, without "
                   "gaps) or a video file (required unless --manifest)")
    s.add_argument("--masks", help="the prior for the variant: a folder of 0/255 PNGs naming the same frame numbers as "
                   "--frames, or a .safetensors stack (required unless --variant none)")
    s.add_argument("--model", default="da3", choices=("da3", "mapanything", "vggt", "pi3", "learned", "simulated",
                                                      "standin", "dust3r", "mast3r", "monst3r", "fast3r", "cut3r",
                                                      "streamvggt", "spann3r"),
                   help="da3 (the default: installed with maskattn) / mapanything / vggt / pi3: real networks, each "
                   "needing its weights (--checkpoint FILE) or --random-init (random weights: runs, meaningless "
                   "maps); mapanything, vggt, pi3 need their upstream code (MASKATTN_MAPANYTHING_PATH / "
                   "MASKATTN_VGGT_PATH / MASKATTN_PI3_PATH, see README); simulated: the chunk simulator replaying a "
                   "`maskattn synth` folder (not a model); standin: the random-weight stand-in network; "
                   "learned: the small network shipped with its weights (trained on synthetic rooms; maskattn/models/MODEL.md); "
                   "dust3r / mast3r / monst3r / fast3r / cut3r / streamvggt / spann3r: the pointmap families' small "
                   "random-weight builds from their upstream code (--random-init; MASKATTN_<FAMILY>_PATH, docs/MODELS.md)")
    s.add_argument("--checkpoint", default=_MAPANYTHING_HUB,
                   help="model=mapanything: a folder its save_pretrained wrote, or a hub repo hf:owner/name (default: "
                   "facebook/map-anything; built offline either way, docs/MODELS.md); model=da3: a local "
                   "state-dict file; model=vggt / pi3: a local state dict of the full-size released model; "
                   "model=learned: weights written by `python -m maskattn.models.train` (default: the shipped ones)")
    s.add_argument("--random-init", action="store_true", help="model=da3 / vggt / pi3 / mapanything / learned / the pointmap families: random weights, offline (for trials "
                   "and tests; vggt, pi3, mapanything and the pointmap families are built small; for every model a nominal pinhole (focal = frame width) stands in for "
                   "the camera random weights cannot predict; summary.json records checkpoint random-init and intrinsics_source nominal)")
    s.add_argument("--input-size", type=int, help="the network's input size: model=da3: the longer side it resizes "
                   "to (default 504, upstream's process_res); model=vggt: the input width (default 518, upstream's); "
                   "model=pi3: the input pixel limit (default 255000, upstream's); the pointmap families (dust3r, ...): DUSt3R "
                   "load_images' size (default 512; 224 = its short-side rule; streamvggt: VGGT's width, 518); smaller runs faster")
    s.add_argument("--intrinsics", nargs="+", metavar="K",
                   help="the frames' camera for a network model: nominal (the pinhole --random-init uses, focal = frame "
                   "width, principal point at the centre) or FX FY CX CY in pixels of the frames; replaces the model's "
                   "own cameras, and the pointmap families fit with it (default: its own; --random-init: nominal; summary.json records intrinsics_source "
                   "nominal / given)")
    s.add_argument("--align-iters", type=int, help="model=dust3r / mast3r / monst3r: the iterations of upstream's global "
                   "alignment of each chunk's pairs (default 300, upstream's demos); fewer runs faster")
    s.add_argument("--heads", action="store_true",
                   help="also keep dynamic tokens out of the prediction heads (mask_dynamic(heads=True)): pooled poses "
                   "and per-pixel outputs at static pixels see static content only; off = the paper's method "
                   "(network models, gating variants)")
    s.add_argument("--synthetic", help="the `maskattn synth` folder (model=simulated; default: the frames' parent)")
    s.add_argument("--chunk", type=int, default=180, help="frames per chunk (after --stride)")
    s.add_argument("--overlap", type=int, default=90, help="frames each chunk shares with the previous one (>= 3)")
    s.add_argument("--stride", type=int, default=1, help="keep every STRIDE-th frame")
    s.add_argument("--variant", default="cumulative", choices=("none", "blackout", "dynamic", "cumulative"),
                   help="none: baseline; blackout: masked pixels blanked; dynamic / cumulative: attention gating with "
                   "that prior")
    s.add_argument("--stitch", default="dense", choices=("centers", "dense", "graph"),
                   help="Sim(3) stitching: overlap camera centres, dense static pixels, or dense + pose graph")
    s.add_argument("--gt", help="ground-truth TUM trajectory, one pose per frame (default: the synth folder's with "
                   "model=simulated, else none)")
    s.add_argument("--fps", type=float, help="frame rate (> 0) for the TUM timestamps (default: the video's own, "
                   "as its file records it; for a frames folder, which records none, 30, with a warning)")
    s.add_argument("--noise", type=float, default=0.5, help="simulator noise (model=simulated)")
    s.add_argument("--outliers", type=float, default=0.0, help="simulator outlier-frame fraction (model=simulated)")
    s.add_argument("--seed", type=int, default=0, help="seed of the simulator's noise (model=simulated) and of the "
                   "random weights (--random-init)")
    s.add_argument("--overwrite", action="store_true", help="rerun into an --out that holds a run of other options "
                   "(or of an earlier maskattn): the new run is built beside it and replaces it only once complete")
    s.add_argument("--no-resume", action="store_true", help="recompute every chunk; by default a chunk saved in --out is "
                   "reused only if it was made with the same model, settings, frames and masks")
    s.add_argument("--conf-quantile", type=float, default=0.1,
                   help="fusion drops each chunk's least confident points below this quantile (0 keeps all)")
    s.add_argument("--voxel", type=float,
                   help="fusion voxel size in the units of chunk 0 (default: 1/200 of its median depth)")
    s.add_argument("--out", default="-", help="the run folder (required unless --manifest)")
    s.add_argument("--manifest", help='many videos in one call: JSON {"runs": [{"frames": DIR, "out": DIR, "masks": …, '
                   '<any option above>: …}, …]}; each run\'s keys override the command line\'s options; paths are read '
                   'as on the command line (relative to the current folder, not the manifest\'s); all runs are '
                   "checked before the first starts, one executor serves them all")
    s.add_argument("--executor", default="sequential", choices=("sequential", "ray"),
                   help="where chunk inference runs: here, or as Ray tasks (pip install 'maskattn[ray]'); the run "
                   "folder is the same either way")
    s.add_argument("--address", help="executor=ray: an existing cluster (ray://HEAD:10001, or auto on a node of it); "
                   "default: a local Ray instance on this machine's CPUs")
    s.add_argument("--cpus-per-task", type=float, help="executor=ray: CPUs each chunk task holds (default 1)")
    s.add_argument("--gpus-per-task", type=float, help="executor=ray: GPUs each chunk task holds (default: 1 when "
                   "--device is cuda, else 0); each task runs on the GPU Ray assigned it")
    s.add_argument("--device", default="auto", help="network models: auto (cuda when available; with --executor ray, "
                   "cuda when --gpus-per-task > 0), cpu, cuda or cuda:N; recorded in every chunk by type (cpu / cuda)")
    s.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "fp16"),
                   help="network models: the forward's autocast precision; auto = fp32 on the CPU, bf16 on a CUDA GPU "
                   "that supports it (else fp16), as upstream's demos run; part of every chunk's identity, so resume "
                   "never mixes precisions")
    s.set_defaults(func=cmd_reconstruct, parser=s)

    s = cmd("eval", "the paper's metrics for runs of one video (Tables 2 and 3), ATE / RPE, fused map vs truth")
    s.add_argument("runs", nargs="+", metavar="run", help="run folders written by `maskattn reconstruct` (several: runs "
                   "of one video, e.g. a baseline and a masked run, each scored against the same masks and truth; "
                   "refused where their summary.json frames digests differ)")
    s.add_argument("--prior", metavar="DIR", help="the --out of `maskattn prior`: the evaluation masks it wrote there "
                   "(footprint/, and instantaneous/ where the onsets were windows); what fills a missing one is said")
    s.add_argument("--masks-instant", help="instantaneous evaluation masks (folder of PNGs or .safetensors; "
                   "default: --prior's instantaneous/)")
    s.add_argument("--masks-footprint", help="footprint evaluation masks (default: --prior's footprint/)")
    s.add_argument("--gt", help="ground-truth TUM trajectory of the whole video (ATE / RPE)")
    s.add_argument("--synthetic", help="the `maskattn synth` folder: true poses and static geometry (fused-map scores)")
    s.add_argument("--tau", type=float, default=0.05, help="fused-map threshold τ (ground-truth units)")
    s.add_argument("--max-chunk-points", type=int, default=100000, help="subsample each chunk's cloud to at most this "
                   "many points for metrics (A) and (C) (was --max-points, deprecated)")
    s.add_argument("--max-points", dest="max_chunk_points", type=int, action=_Deprecated, new="--max-chunk-points")
    s.add_argument("--units", default="chunk", choices=("chunk", "global"),
                   help="e_cen and B: chunk c's units (the paper) or the stitched frame's")
    s.add_argument("--rho-eps", default="absolute", choices=("absolute", "relative"),
                   help="ρ's ε = 0.05: absolute (the paper) or × the chunk's median depth")
    s.add_argument("--static-from", default="footprint", choices=("footprint", "instantaneous"),
                   help="the evaluation mask that defines static pixels for B_static / D_static")
    s.add_argument("--show", type=int, nargs="+", metavar="FRAME", help="frames of reprojection.png (none given: 3 spread over the run)")
    s.set_defaults(func=cmd_eval)

    s = cmd("compare", "several evaluated runs side by side (markdown + JSON + PNG)")
    s.add_argument("runs", nargs="+", help="run folders, each evaluated with `maskattn eval`")
    s.add_argument("--out", help="the folder to write compare.md, compare.json and compare.png into (default: print "
                   "the markdown only; the old form, a FILE.md, is deprecated)")
    s.set_defaults(func=cmd_compare)

    s = cmd("view", "a run as a rerun recording (.rrd): clouds, cameras, images, depth, masks")
    s.add_argument("run", help="a run folder written by `maskattn reconstruct`")
    s.add_argument("--rrd", required=True, help="write the recording here")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --rrd")
    s.add_argument("--spawn", action="store_true", help="then open it in the rerun viewer, where there is a display")
    s.add_argument("--gt", help="ground-truth TUM trajectory of the whole video")
    s.add_argument("--masks", help="the prior to overlay (folder of PNGs or .safetensors)")
    s.add_argument("--max-points", type=int, default=1000000, help="write at most this many points of the fused map "
                   "(subsampled evenly)")
    s.set_defaults(func=cmd_view)

    s = cmd("export", "a run as a GLB (cloud + camera frustums) and / or a COLMAP text model")
    s.add_argument("run", help="a run folder written by `maskattn reconstruct`")
    s.add_argument("--glb", help="write a binary glTF here")
    s.add_argument("--colmap", help="write a COLMAP model here (images/ and sparse/0/*.txt)")
    s.add_argument("--max-points", type=int, default=1000000, help="write at most this many points of the fused map "
                   "(subsampled evenly) into the COLMAP points3D")
    s.add_argument("--opencv", action="store_true",
                   help="GLB in the run's OpenCV frame (default: the first camera's, y-up for glTF viewers)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --glb file and --colmap folder")
    s.set_defaults(func=cmd_export)

    s = cmd("verify", "certify masking on a family's random-weight build: zero weight on masked keys, static "
                      "tokens and outputs bit-identical (exit 1 if attention or tokens are not exact; with --heads, "
                      "also if any output at static pixels moved)")
    s.add_argument("--model", required=True, choices=["standin", "vggt", "pi3", "da3", "mapanything", "dust3r", "mast3r",
                                                      "monst3r", "fast3r", "cut3r", "streamvggt", "spann3r"],
                   help="the family to build small with random weights (GitHub-only code: see the README)")
    s.add_argument("--num-frames", type=int, default=None,
                   help="views per forward (default 3; the pairwise dust3r / mast3r / monst3r take 2; the streaming "
                        "streamvggt runs 4 through its own loop, spann3r and cut3r 4 through their forward; was --frames, "
                        "deprecated)")
    s.add_argument("--frames", dest="num_frames", type=int, action=_Deprecated, new="--num-frames")
    s.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="image size (default 56 70; 32 48 for the families with 16-pixel patches; 28 42 for the streaming ones)")
    s.add_argument("--seeds", type=int, default=2, help="noise draws for the masked pixels")
    s.add_argument("--seed", type=int, default=0, help="weights and inputs")
    s.add_argument("--heads", action="store_true", help="verify with heads=True (dynamic tokens kept out of the heads)")
    s.set_defaults(func=cmd_verify)

    s = cmd("segment", "instance masks with persistent ids from SAM2 (points / boxes) or SAM3 (text), in the format "
                       "`maskattn prior` reads")
    s.add_argument("--frames", required=True, help="the video's frames folder (numbered from 0, without gaps) or a video file")
    s.add_argument("--prompts", required=True, help='JSON {"objects": [{"id", "name", "hand", "onset", "prompts": [{"frame", '
                   '"points", "labels", "box": [x, y, w, h]}]} | {"text", "frame", "hand", "onset"}]} in pixels '
                   "(maskattn.segment.prompts)")
    s.add_argument("--out", required=True, help="the folder to write instances/, names.json, onsets.json, segment.json into")
    s.add_argument("--model", default="sam2", choices=("sam2", "sam3"),
                   help="sam2: points / boxes per object, propagated; sam3: text prompts (needs a CUDA GPU)")
    s.add_argument("--checkpoint", help="a local checkpoint: a SAM2 .pt of --config, or sam3.pt (default: none; give "
                   "this or --random-init)")
    s.add_argument("--random-init", action="store_true", help="random weights, offline (trials and tests: the calls, "
                   "shapes, ids and files are real, the masks meaningless)")
    s.add_argument("--config", help="model=sam2: the package's config the checkpoint was trained with "
                   "(sam2.1_hiera_t / _s / _b+ / _l, sam2_hiera_*; default: sam2.1_hiera_t)")
    s.add_argument("--input-size", type=int, help="model=sam2: the network's input size, a multiple of 32 (default: "
                   "the config's 1024; smaller is quicker, for random-init trials; was --image-size, deprecated)")
    s.add_argument("--image-size", dest="input_size", type=int, action=_Deprecated, new="--input-size")
    s.add_argument("--bpe", help="model=sam3: its text vocabulary bpe_simple_vocab_16e6.txt.gz (the wheel lacks it; "
                   "default: the package's assets, or a byte-level one with --random-init)")
    s.add_argument("--device", help="model=sam2: auto (default: cuda if available, else cpu), cpu, cuda or cuda:N")
    s.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), help="model=sam2: autocast precision "
                   "(default auto: bf16 on a GPU as SAM2's demo, fp16 on a GPU without bf16, fp32 on the CPU, where bf16 is "
                   "2.4-3.7x slower; fp16 needs CUDA)")
    s.add_argument("--seed", type=int, default=0, help="seed of the random weights (--random-init)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out, and start afresh "
                   "rather than continue an interrupted run into it (a rerun without it continues one: model=sam2)")
    s.set_defaults(func=cmd_segment)
    return p


def main(argv=None) -> int:
    from maskattn.quiet import quiet

    from maskattn import interrupt

    args = build_parser().parse_args(argv)
    try:
        with interrupt.handled(), quiet(args.verbose):  # SIGTERM as Ctrl-C; third-party chatter held back
            try:  # the error is said inside the quiet block, so the count of hidden lines stays the last line
                rc = args.func(args)
            except MaskAttnError as err:
                print(f"maskattn {args.command}: {err}", file=sys.stderr)
                rc = 2
            except OSError as err:  # a path the checks could not foresee (permissions, a full disk, a vanished file)
                from maskattn.atomic import WRITE_ERRNOS, write_failed

                fault = (write_failed(err.filename, err) if err.errno in WRITE_ERRNOS and err.filename else
                         MaskAttnError("paths that can be read and written", got=str(err),
                                       fix="check the path, its permissions and free space"))
                print(f"maskattn {args.command}: {fault}", file=sys.stderr)
                rc = 2
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: every writer removed its temporary file on the way out
        print(interrupt.message(args.command), file=sys.stderr)
        return interrupt.EXIT_CODE
    return rc or 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
