"""``maskattn`` on the command line: synth, segment, prior, reconstruct, eval, compare, view, export, verify.

    maskattn synth --out data/synth
    maskattn segment --frames data/synth/frames --prompts prompts.json --out data/seg --model sam2 --random-init
    maskattn prior --instances data/synth/instances --hands hand --onsets data/synth/onsets.json --out data/prior
    maskattn reconstruct --frames data/synth/frames --masks data/prior/cumulative --model simulated --out runs/cum
    maskattn eval runs/cum --masks-instant data/prior/instantaneous --masks-footprint data/prior/footprint
    maskattn compare runs/none runs/cum --out runs/compare
    maskattn view runs/cum --rrd runs/cum.rrd --masks data/prior/cumulative
    maskattn export runs/cum --glb runs/cum.glb --colmap runs/cum-colmap
    maskattn verify --model da3

One vocabulary: --frames is the video (a folder of frames or a video file), --num-frames a count of frames,
--input-size the network's input size, --out the folder written into, --max-points the fused-map points written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["main"]

_MAPANYTHING_HUB = "facebook/map-anything"


def _progress(desc):
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return lambda it: tqdm(it, desc=desc, leave=False)


class _Deprecated(argparse.Action):
    """An old spelling kept for one release: stores into the new option's ``dest`` and says so on stderr.

    ``s.add_argument("--frames", dest="num_frames", type=int, action=_Deprecated, new="--num-frames")``"""

    def __init__(self, option_strings, dest, new: str, **kw):
        self.new = new
        kw.setdefault("default", argparse.SUPPRESS)
        kw.setdefault("help", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        _deprecated(parser.prog, option_string, self.new)
        setattr(namespace, self.dest, values)


def _deprecated(prog: str, old: str, new: str) -> None:
    print(f"{prog}: {old} is deprecated and goes in the next release: use {new}", file=sys.stderr)


def _check_out(path, flag: str = "--out", folder: bool = True) -> Path:
    """Refuse an output path that cannot be written, before any work is done."""
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise MaskAttnError(f"{flag} as a folder", got=f"{path}, which is a file", fix=f"give {flag} a new or existing folder")
    parent = path if path.exists() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise MaskAttnError(f"{flag} inside a folder", got=f"{path}: {parent} is a file", fix=f"choose another {flag}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MaskAttnError(f"a writable {flag}", got=f"{parent} is not writable", fix=f"choose another {flag}")
    return path


def _check_fps(fps, flag: str = "--fps") -> None:
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise MaskAttnError(f"{flag} > 0 (frames per second)", got=repr(fps), fix="pass the video's frame rate, e.g. --fps 30")


def _read_json(path, what: str):
    path = Path(path)
    if not path.is_file():
        raise MaskAttnError(f"{what} as a JSON file", got=f"{path} does not exist" if not path.exists() else f"{path} is a folder")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MaskAttnError(f"{what} as valid JSON", got=f"{path}: {err}") from err


def cmd_synth(args) -> None:
    from maskattn.testing import synthetic_sequence
    from maskattn.testing.synthetic_io import write_synthetic

    _check_fps(args.fps)
    _check_out(args.out)
    if args.overwrite:
        from maskattn.atomic import check_replaceable

        check_replaceable(args.out, "maskattn synth")
    seq = synthetic_sequence(args.num_frames, tuple(args.size), seed=args.seed, motion=args.motion, fps=args.fps)
    write_synthetic(seq, args.out, overwrite=args.overwrite)
    print(f"wrote {seq.num_frames} frames of {args.size[0]}×{args.size[1]} ({args.motion}) with ground truth to {args.out}")


_ONSETS = "onsets JSON as {track_id or name: onset | [[start, end], …]} or a list of S-P-O clips"


def _load_onsets(path, inst, fps):
    from maskattn.prior import normalise_onsets, onsets_from_spo

    data = _read_json(path, "--onsets")
    if isinstance(data, list):  # S-P-O clip predictions
        units = "seconds" if fps else "frames"
        return onsets_from_spo(data, inst.names, fps=fps, units=units)
    if not isinstance(data, dict):
        raise MaskAttnError(_ONSETS, got=f"{type(data).__name__} in {path}", fix="see `maskattn prior --help`")
    out = {}
    for key, value in data.items():
        ids = [int(key)] if key.strip().isdigit() else sorted(inst.resolve([key]))  # a track name: whole words
        for tid in ids:
            if tid in out:
                raise MaskAttnError("one onset entry per track", got=f"track {tid} given twice (key {key!r}) in {path}")
            out[tid] = value
    normalise_onsets(out)  # refuse null / strings / fractions here, naming the file
    return out


def _load_names(args):
    names_file = Path(args.names) if args.names else Path(args.instances).parent / "names.json"
    if not args.names and not names_file.exists():
        return {}
    data = _read_json(names_file, "--names")
    if not isinstance(data, dict) or not all(isinstance(k, str) and k.strip().isdigit() and isinstance(v, str)
                                             for k, v in data.items()):
        raise MaskAttnError('names JSON as {"<track id>": "<name>", …}', got=f"{str(data)[:60]} in {names_file}",
                            fix='e.g. {"1": "left hand", "3": "cup"}')
    return {int(k): v for k, v in data.items()}


def _near_hand(text):
    if text is None:
        return None
    parts = text.split(",")
    try:
        r, tau = (float(v) for v in parts)
    except ValueError:
        raise MaskAttnError("--near-hand R,TAU (pixels, fraction), e.g. 10,0.3", got=repr(text)) from None
    if not (math.isfinite(r) and r >= 0 and 0 <= tau <= 1):
        raise MaskAttnError("--near-hand R,TAU with R >= 0 and 0 <= TAU <= 1", got=repr(text))
    return r, tau


def cmd_prior(args) -> None:
    from maskattn.prior import dynamic_prior, evaluation_masks, normalise_onsets
    from maskattn.prior.io import read_instances
    from maskattn.prior.output import check_prior_out, write_prior_outputs

    from maskattn.guards import check_apart

    _check_fps(args.fps)
    out = _check_out(args.out)
    check_apart([("--out", out)], [("--instances", args.instances), ("--onsets", args.onsets), ("--names", args.names),
                                   ("--frames", args.frames)])
    near = _near_hand(args.near_hand)
    names = _load_names(args)
    inst = read_instances(args.instances, names)
    inst.check_names(names, args.names or str(Path(args.instances).parent / "names.json"))
    hands = inst.resolve([h.strip() for h in args.hands.split(",") if h.strip()])
    onsets = _load_onsets(args.onsets, inst, args.fps)
    frames = None
    if args.frames:
        from maskattn.frameindex import same_numbers
        from maskattn.recon.frames import FrameSource

        src = FrameSource(args.frames)
        folder = Path(args.instances)
        if folder.is_dir() and any(q.is_dir() for q in folder.iterdir()) and inst.num_frames <= len(src):
            inst.num_frames = len(src)  # per-object folders hold no file where no object is: trailing frames are empty
        same_numbers(src.numbers, list(range(inst.num_frames)), "frames", "instance-mask frames")
        if src.size != tuple(inst.size):
            raise MaskAttnError(f"frames of the masks' size {inst.size}", got=f"{src.size} in {args.frames}")
        frames = src.stack(range(len(src)))
    check_prior_out(out, args.overwrite)  # before any work: earlier outputs are refused, or all replaced
    D = dynamic_prior(inst, hands, onsets, mode=args.mode, near_hand=near, progress=_progress("prior"))
    windows = normalise_onsets(onsets)
    has_windows = all(end is not None for ws in windows.values() for _, end in ws)
    evals = evaluation_masks(inst, hands, onsets) if has_windows else {}
    write_prior_outputs(out, args.mode, D, evals, frames, overwrite=args.overwrite)  # all or nothing
    print(f"prior ({args.mode}): {len(D)} frames, {100 * D.mean():.1f}% dynamic; hands {sorted(hands)}; wrote {out}")
    from maskattn.signals import emit, run_checks, unmasked_tracks

    emit(unmasked_tracks(inst.track_ids, hands, onsets, args.mode) + run_checks(dynamic_fraction=float(D.mean())))
    if not has_windows:
        print("evaluation masks need interaction windows (start, end); only onsets were given, so none were written")


def _masks_from(path, n):
    from maskattn.prior.io import read_prior_pngs, read_prior_safetensors

    p = Path(path)
    m = read_prior_safetensors(p) if p.suffix == ".safetensors" else read_prior_pngs(p)
    if len(m) != n:
        raise MaskAttnError(f"{n} masks, one per frame", got=f"{len(m)} in {path}")
    return m


def _simulated(args, src):
    from maskattn.testing import SimulatedReconstructor
    from maskattn.testing.synthetic_io import open_synthetic

    synth = Path(args.synthetic) if args.synthetic else Path(args.frames).parent
    if not (synth / "depth.safetensors").exists():
        raise MaskAttnError("--model simulated on a `maskattn synth` folder: it replays that folder's "
                            "ground truth, it is not a model", got=f"{args.frames}, with no synth folder at {synth}",
                            fix=f"for a real video pass {_real_models_hint()}; for synthetic data pass --synthetic DIR")
    seq = open_synthetic(synth)  # read per chunk: memory O(chunk), however long the clip
    last = seq.num_frames - 1
    if len(src) != seq.num_frames or not np.array_equal(src[0], seq.rgb[0]) or not np.array_equal(src[len(src) - 1], seq.rgb[last]):
        raise MaskAttnError("--frames to be the frames of the --synthetic folder the simulator replays",
                            got=f"{len(src)} frames in {args.frames} that differ from the {seq.num_frames} of {synth}",
                            fix=f"pass that folder's frames/ (or, for a real video, {_real_models_hint()})")
    return SimulatedReconstructor(seq, noise=args.noise, outlier_fraction=args.outliers, seed=args.seed), seq.cam2world


def _real_models_hint() -> str:
    """The --model values that run on a real video here (their code importable), for an error's fix."""
    from maskattn.families import availability

    shipped = "--model learned (the small network shipped with its weights, trained on synthetic rooms only)"
    ready = [f for f in ("da3", "mapanything", "vggt", "pi3") if availability()[f] is None]
    if not ready:
        return (f"{shipped}, or --model standin (random weights, a smoke test); no other network is installed: "
                "`make demo` installs da3 (see README)")
    return f"{shipped}, or " + " or ".join(f"--model {f}" for f in ready) + " (--checkpoint FILE of its weights, or --random-init)"


def _paired_masks(args, src):
    from maskattn.frameindex import same_numbers
    from maskattn.prior.io import prior_png_numbers

    from maskattn.recon.masksource import MaskSource

    p = Path(args.masks)
    if not p.exists():
        raise MaskAttnError("--masks as a folder of mask PNGs or a .safetensors stack", got=f"{p} does not exist")
    if p.suffix != ".safetensors" and not p.is_dir():
        raise MaskAttnError("--masks as a folder of mask PNGs or a .safetensors stack", got=str(p))
    masks = MaskSource(p)  # read per chunk, never the whole video at once
    if len(masks) != len(src):
        raise MaskAttnError(f"{len(src)} masks, one per frame", got=f"{len(masks)} in {p}")
    if p.is_dir() and src.files:  # both name their frames: they must name the same ones
        same_numbers(src.numbers, prior_png_numbers(p), "frames", "masks")
    if masks.shape[1:] != tuple(src.size):
        raise MaskAttnError(f"masks at the frames' resolution {tuple(src.size)}", got=f"{masks.shape[1:]} in {p}",
                            fix="build the prior from instance masks of these frames")
    return masks


def _report_resume(summary, resumed_flag: bool) -> None:
    r = summary.get("resume") or {}
    if not resumed_flag or not r:
        return
    redo = [x for x in r.get("recomputed", []) if x["reason"] != "not saved yet"]
    fresh = len(r.get("recomputed", [])) - len(redo)
    if r.get("reused") or redo:
        print(f"resume: reused {r.get('reused', 0)} of {summary['num_chunks']} saved chunks, "
              f"recomputed {len(redo)} that differ" + (f", computed {fresh} new" if fresh else ""))
        for x in redo[:10]:
            print(f"  chunk {x['chunk']}: {x['reason']}")


def _da3(args):
    """DA3 with random weights (--random-init) or a local state dict of its da3-small architecture (--checkpoint FILE)."""
    from maskattn.recon.reconstructors import DA3Reconstructor
    from maskattn.families import build

    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    if not args.random_init and not ckpt:
        raise MaskAttnError("--model da3 (the default) with --checkpoint FILE (its weights) or --random-init (random "
                            "weights, for trials)", got="neither",
                            fix="pass --checkpoint a .safetensors / .pt state dict of DA3's da3-small network, or "
                                "--random-init; for a `maskattn synth` folder pass --model simulated")
    model = build("da3", seed=args.seed).model
    if ckpt:
        from maskattn.recon.weights import load_weights, read_weights

        load_weights(model, read_weights(ckpt, "da3", "da3-small"), family="da3", configuration="da3-small", path=ckpt)
    # random weights predict no usable camera: a nominal pinhole of the frames stands in (recorded in summary.json)
    size = {} if args.input_size is None else {"process_res": args.input_size}
    return DA3Reconstructor(model.eval(), checkpoint=ckpt or "random-init", heads=args.heads,
                            intrinsics=None if ckpt else "nominal", placement=_placement(args), **size)


def _learned(args):
    """The learned model: its shipped weights, a retrained file (--checkpoint FILE) or untrained ones (--random-init)."""
    from maskattn.recon.learned import learned_reconstructor

    placement = _placement(args)  # before reading the weights
    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    return learned_reconstructor(ckpt, random_init=args.random_init, seed=args.seed, heads=args.heads,
                                 placement=placement)


def _mapanything_class():
    try:
        from mapanything.models import MapAnything
    except ImportError as err:
        raise MaskAttnError("the mapanything package for --model mapanything", got="not importable",
                            fix="install MapAnything from its repository and its weights (see README), or "
                                "--random-init with MASKATTN_MAPANYTHING_PATH / MASKATTN_DINOV2_PATH naming "
                                "checkouts, for a trial") from err
    return MapAnything


def _network(args, src):
    """VGGT / π³ (upstream checkouts): the small random-weight build (--random-init) or the full-size one with a local
    state dict (--checkpoint FILE); MaskAttnError naming MASKATTN_VGGT_PATH / MASKATTN_PI3_PATH when not importable."""
    from maskattn.recon.networks import network_reconstructor

    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    if args.random_init == bool(ckpt):
        raise MaskAttnError(f"--model {args.model} with either --random-init (random weights, for trials) or "
                            "--checkpoint FILE", got="both" if ckpt else "neither",
                            fix=f"pass --random-init, or --checkpoint the released {args.model} weights (.safetensors / .pt)")
    # random weights predict no usable camera: a nominal pinhole of the frames stands in (recorded in summary.json)
    return network_reconstructor(args.model, checkpoint=ckpt, seed=args.seed, heads=args.heads,
                                 input_size=args.input_size, intrinsics=None if ckpt else "nominal",
                                 placement=_placement(args))


def _placement(args):
    """``--device`` / ``--precision`` resolved (``maskattn.recon.device``); None for the simulator, which runs no network.

    With ``--executor ray`` the network runs in the tasks, not here: ``auto`` is CUDA when each task holds a GPU
    (``--gpus-per-task`` > 0) and the device is checked in the task, where Ray has set the GPU it assigned."""
    from maskattn.recon.device import resolve

    if args.model == "simulated":
        if args.device != "auto" or args.precision != "auto":
            raise MaskAttnError("--device / --precision only with a network --model", got="--model simulated (no network)",
                                fix="drop them, or pass --model learned / standin / da3 / vggt / pi3 / mapanything")
        return None
    if args.executor != "ray":
        return resolve(args.device, args.precision)
    device, gpus = args.device, args.gpus_per_task
    if device == "auto":
        device = "cuda" if gpus else "cpu" if gpus == 0 else "auto"
    placement = resolve(device, args.precision, here=device == "auto")
    if placement.type == "cuda":
        if placement.device != "cuda":
            raise MaskAttnError("--device cuda (no index) with --executor ray: each task runs on the GPU Ray assigns it",
                                got=f"--device {args.device}", fix="pass --device cuda")
        if gpus == 0:
            raise MaskAttnError("--gpus-per-task > 0 for --device cuda with --executor ray", got="--gpus-per-task 0",
                                fix="pass --gpus-per-task 1 (or --device cpu)")
    return placement


def _executor(args):
    from maskattn.recon.executors import executor_from

    if args.executor != "ray":
        given = [f for f, v in (("--address", args.address), ("--cpus-per-task", args.cpus_per_task),
                                ("--gpus-per-task", args.gpus_per_task)) if v is not None]
        if given:
            raise MaskAttnError(f"{', '.join(given)} only with --executor ray", got=f"--executor {args.executor}",
                                fix="add --executor ray, or drop them")
        return executor_from("sequential")
    gpus = args.gpus_per_task
    if gpus is None and args.model != "simulated":  # a CUDA placement asks Ray for one GPU per chunk task
        gpus = 1.0 if _placement(args).type == "cuda" else 0.0
    return executor_from("ray", address=args.address, cpus_per_task=1 if args.cpus_per_task is None else args.cpus_per_task,
                         gpus_per_task=gpus)


def _manifest_runs(args) -> list:
    """The runs of ``--manifest``: each entry's options over the command line's, all checked before any runs."""
    parser = args.parser
    if args.frames or args.out != "-":
        raise MaskAttnError("--frames and --out inside the manifest's runs, not on the command line with --manifest",
                            got=f"--frames {args.frames} --out {args.out}", fix="give each run its frames and out")
    data = _read_json(args.manifest, "--manifest")
    runs = data.get("runs") if isinstance(data, dict) else data
    if not isinstance(runs, list) or not runs or not all(isinstance(r, dict) for r in runs):
        raise MaskAttnError('a manifest {"runs": [{"frames": DIR, "out": DIR, …}, …]} (or the list itself) with at '
                            "least one run", got=f"{type(runs).__name__} in {args.manifest}",
                            fix="one object per video, its keys the options of `maskattn reconstruct`")
    actions = {a.dest: a for a in parser._actions if a.option_strings}
    out, seen = [], {}
    for i, entry in enumerate(runs):
        run = argparse.Namespace(**vars(args))
        run.manifest = None
        for key, value in entry.items():
            dest = str(key).lstrip("-").replace("-", "_")
            action = actions.get(dest)
            if action is None or dest in ("manifest", "executor", "address", "cpus_per_task", "gpus_per_task", "device",
                                          "help"):
                raise MaskAttnError(f"run {i} of {args.manifest}: options of `maskattn reconstruct` as keys",
                                    got=repr(key), fix="see `maskattn reconstruct --help`; the executor is set once, "
                                                       "on the command line, and so is --device")
            if action.nargs == 0:
                if not isinstance(value, bool):
                    raise MaskAttnError(f"run {i}: {key} true or false", got=repr(value))
                setattr(run, dest, value)
                continue
            value = _exact(value, action.type, f"run {i}: {key}")
            if action.choices is not None and value not in action.choices:
                raise MaskAttnError(f"run {i}: {key} in {tuple(action.choices)}", got=repr(value))
            setattr(run, dest, value if value is None or action.type is not None else str(value))
        if not run.frames or not run.out or run.out == "-":
            raise MaskAttnError(f"run {i} of {args.manifest} with frames and out", got=json.dumps(entry)[:200])
        where = Path(run.out).resolve()
        if where in seen:
            raise MaskAttnError("one out folder per run", got=f"runs {seen[where]} and {i} both write {run.out}")
        seen[where] = i
        _check_out(run.out)
        if not Path(run.frames).exists():
            raise MaskAttnError(f"run {i}: frames that exist", got=str(run.frames))
        out.append(run)
    for i, run in enumerate(out):  # once every run's options are known good
        _plan_up_front(run, i)
    _recon_apart(out)
    return out


def _exact(value, kind, where: str):
    """A manifest value of exactly the option's type: no float cut to an int, no bool taken as a number."""
    if value is None or kind is None:
        if value is not None and not isinstance(value, str):
            raise MaskAttnError(f"{where} as a string", got=f"{value!r} ({type(value).__name__})")
        return value
    if kind in (int, float):
        ok = not isinstance(value, bool) and (isinstance(value, int) or (kind is float and isinstance(value, float)))
        if not ok:
            raise MaskAttnError(f"{where} as {'an integer' if kind is int else 'a number'}",
                                got=f"{value!r} ({type(value).__name__})",
                                fix="write the number itself, e.g. 180, not 180.5, \"180\" or true")
        return value
    try:
        return kind(value)
    except (TypeError, ValueError) as err:
        raise MaskAttnError(f"{where} as {getattr(kind, '__name__', 'a value')}", got=repr(value)) from err


def _plan_up_front(run, i: int) -> None:
    """What the chunk plan can refuse (chunk, overlap, stride against the frames), before any run starts."""
    from maskattn.recon.chunks import plan_chunks
    from maskattn.recon.frames import FrameSource

    try:
        plan_chunks(len(FrameSource(run.frames)), run.chunk, run.overlap, run.stride)
    except MaskAttnError as err:
        raise MaskAttnError(f"run {i} ({run.out}): {err.expected}", got=err.got, fix=err.fix) from err


def cmd_reconstruct(args) -> int | None:
    if args.manifest:
        runs = _manifest_runs(args)
    elif not args.frames or args.out == "-":
        raise MaskAttnError("--frames and --out (or --manifest FILE for many videos)",
                            got=f"--frames {args.frames} --out {args.out}")
    else:
        runs = [args]
    failed = []
    with _executor(args) as executor:
        for i, run in enumerate(runs):
            if len(runs) > 1:
                print(f"[{i + 1}/{len(runs)}] {run.frames} → {run.out}")
            try:
                _reconstruct_one(run, executor)
            except MaskAttnError as err:
                if len(runs) == 1:
                    raise
                print(f"maskattn reconstruct: run {i} ({run.out}): {err}", file=sys.stderr)
                failed.append(i)
    if failed:
        print(f"{len(failed)} of {len(runs)} runs failed: {failed}", file=sys.stderr)
        return 2
    return None


def _recon_apart(runs) -> None:
    """Every run's --out apart from every run's inputs and outside every other run folder (before any work)."""
    from maskattn.guards import check_apart, check_not_inside_a_run

    inputs = []
    for r in runs:
        local = r.checkpoint if r.checkpoint != _MAPANYTHING_HUB and Path(r.checkpoint).exists() else None
        inputs += [("--frames", r.frames), ("--masks", r.masks), ("--gt", r.gt), ("--checkpoint", local)]
    for r in runs:
        check_apart([("--out", r.out)], inputs + [(f"the --out of another run", o.out) for o in runs if o is not r])
        check_not_inside_a_run(r.out)


def _reconstruct_one(args, executor) -> None:
    from maskattn.recon.runlock import run_lock

    _check_fps(args.fps)
    _check_out(args.out)
    _recon_apart([args])
    with run_lock(args.out):  # one writer per run folder, from before the model loads until summary.json is final
        _reconstruct_locked(args, executor)


def _reconstruct_locked(args, executor) -> None:
    from maskattn.recon.frames import FrameSource
    from maskattn.recon.pipeline import run_pipeline
    from maskattn.recon.stitch import transitions_line
    from maskattn.testing import StandinReconstructor

    if args.input_size is not None and args.model not in ("vggt", "pi3", "da3"):
        raise MaskAttnError("--input-size only with --model da3, vggt or pi3", got=f"--model {args.model}",
                            fix="drop --input-size")
    if args.input_size is not None and args.input_size < 14:
        raise MaskAttnError("--input-size >= 14 (one patch)", got=str(args.input_size), fix="e.g. --input-size 252")
    src = FrameSource(args.frames)
    gt = None
    if args.model == "simulated":
        _placement(args)  # refuses --device / --precision: the simulator runs no network
        recon, gt = _simulated(args, src)
    elif args.model == "standin":
        recon = StandinReconstructor(heads=args.heads, placement=_placement(args))
    elif args.model == "da3":
        recon = _da3(args)
    elif args.model in ("vggt", "pi3"):
        recon = _network(args, src)
    elif args.model == "learned":
        recon = _learned(args)
    elif args.random_init:  # MapAnything's own code built small from its hydra configs, random weights
        from maskattn.recon.reconstructors import MapAnythingReconstructor
        from maskattn.families import build

        if args.checkpoint != _MAPANYTHING_HUB:
            raise MaskAttnError("--model mapanything with either --random-init or --checkpoint", got="both",
                                fix="drop one of them")
        recon = MapAnythingReconstructor(build("mapanything", seed=args.seed).model.eval(), checkpoint="random-init",
                                         heads=args.heads, intrinsics="nominal", placement=_placement(args))
    else:
        from maskattn.recon.reconstructors import MapAnythingReconstructor
        from maskattn.recon.weights import model_from_folder

        placement = _placement(args)  # before reading the weights
        # never from_pretrained: its config may name a pickle that MapAnything's constructor would unpickle
        recon = MapAnythingReconstructor(model_from_folder(args.checkpoint, "mapanything", _mapanything_class).eval(),
                                         checkpoint=args.checkpoint, heads=args.heads, placement=placement)
    if args.gt:
        from maskattn.recon.export import read_tum

        gt = read_tum(args.gt)[1]
        if len(gt) != len(src):
            raise MaskAttnError(f"--gt with one pose per frame ({len(src)})", got=f"{len(gt)} poses in {args.gt}",
                                fix="give the ground-truth trajectory of this very video")
    masks = _paired_masks(args, src) if args.masks else None
    res = run_pipeline(recon, src, chunk=args.chunk, overlap=args.overlap, stride=args.stride, variant=args.variant,
                       masks=masks, stitch_method=args.stitch, out_dir=args.out, gt=gt, fps=args.fps,
                       resume=not args.no_resume, voxel=args.voxel, conf_quantile=args.conf_quantile,
                       executor=executor)
    if gt is not None:
        from maskattn.metrics import ate
        from maskattn.recon.export import write_json

        res.summary["ate_sim3"] = ate(res.stitched.cam2world, np.asarray(gt)[res.stitched.frames], "sim3")
        write_json(Path(args.out) / "summary.json", res.summary)
    tr = res.stitched.transitions
    _report_resume(res.summary, not args.no_resume)
    if res.summary.get("retired_metrics"):
        print(f"removed {' and '.join(res.summary['retired_metrics'])} of the run this one replaced: "
              f"evaluate it again with `maskattn eval {args.out}`")
    print(f"{res.summary['num_chunks']} chunks, {len(res.stitched.frames)} frames, {len(res.fusion)} fused points → {args.out}")
    if tr:
        print(f"overlap centre RMSE before → after: {np.mean([t.rmse_before for t in tr]):.4g} → "
              f"{np.mean([t.rmse_after for t in tr]):.4g}; {transitions_line(tr)}")
    if "ate_sim3" in res.summary:
        print(f"ATE (Sim(3)-aligned) RMSE: {res.summary['ate_sim3']['rmse']:.4g}")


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
        from maskattn.recon.export import read_tum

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


def cmd_compare(args) -> None:
    from maskattn.atomic import atomic_path
    from maskattn.metrics import format_tables
    from maskattn.metrics.run import load_metrics, run_names
    from maskattn.recon.export import write_json

    out = None
    if args.out and args.out.endswith(".md") and not Path(args.out).is_dir():  # the old form: the markdown's file name
        _deprecated("maskattn compare", f"--out FILE.md ({args.out})", f"--out FOLDER (e.g. {Path(args.out).parent / 'compare'}), "
                    "which gets compare.md, compare.json and compare.png")
        out = Path(args.out)
    elif args.out:
        folder = _check_out(args.out)
        out = folder / "compare.md"
    if out is not None:
        from maskattn.guards import check_apart

        check_apart([("--out", out), ("--out's .json", out.with_suffix(".json")), ("--out's .png", out.with_suffix(".png")),
                     ("--out's _renders.png", out.with_name(f"{out.stem}_renders.png"))],
                    [("the run", r) for r in args.runs])
    names = run_names(args.runs)
    runs = {name: load_metrics(path) for name, path in zip(names, args.runs)}
    md = format_tables(runs) + "\n\n" + _provenance_table(runs)
    views = None
    if out is not None:  # the renders, checked (ghost flags, shared frames) before anything is written
        from maskattn.metrics.side_by_side import side_by_side_views

        views = side_by_side_views(dict(zip(names, args.runs)), runs)
    print(md)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out) as tmp:
            tmp.write_text(md + "\n")
        write_json(out.with_suffix(".json"), {"runs": {n: {"provenance": m.get("provenance"), "stitch": m.get("stitch"),
                                                            "metrics": m} for n, m in runs.items()}})
        try:
            from maskattn.metrics.plots import plot_comparison

            plot_comparison(out.with_suffix(".png"), runs)
            from maskattn.metrics.side_by_side import plot_side_by_side  # the runs' renders, ghosts in red

            plot_side_by_side(out.with_name(f"{out.stem}_renders.png"), dict(zip(names, args.runs)), runs, views=views)
        except ImportError:  # pragma: no cover
            pass
        print(f"wrote {out}, {out.with_suffix('.json')}, {out.with_suffix('.png')} and {out.with_name(f'{out.stem}_renders.png')}")


def _provenance_table(runs: dict) -> str:
    cols = ("model", "network", "variant", "stitcher", "chunk/overlap/stride", "flagged transitions", "degenerate",
            "fallbacks")
    lines = ["**Provenance** — what produced each run (from its summary.json) and its stitch flags", "",
             "| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, m in runs.items():
        p, st = m.get("provenance") or {}, m.get("stitch") or {}
        net = {True: "network", False: "simulator", None: "?"}[p.get("is_network")]
        ckpt = p.get("checkpoint") or (p.get("reconstructor_identity") or {}).get("checkpoint")
        model = str(p.get("reconstructor")) + (f" ({ckpt})" if ckpt else "")
        vals = (model, net, p.get("variant"), p.get("stitcher"), f"{p.get('chunk')}/{p.get('overlap')}/{p.get('stride')}",
                ", ".join(map(str, st.get("flagged") or [])) or "none",
                ", ".join(map(str, st.get("degenerate") or [])) or "none",
                ", ".join(f"{k}→{v}" for k, v in (st.get("fallbacks") or {}).items()) or "none")
        lines.append(f"| {name} | " + " | ".join(str(v) for v in vals) + " |")
    lines.append("")
    lines.append("Paths: " + "; ".join(f"{n} = {(m.get('provenance') or {}).get('path')}" for n, m in runs.items()))
    return "\n".join(lines)


def cmd_view(args) -> None:
    from maskattn.recon.export import read_tum
    from maskattn.recon.pipeline import load_run
    from maskattn.viewer import spawn_viewer, write_rrd

    from maskattn.guards import check_apart

    check_apart([("--rrd", args.rrd)], [("the run", args.run), ("--gt", args.gt), ("--masks", args.masks)])
    if Path(args.rrd).exists() and not args.overwrite:
        raise MaskAttnError("an --rrd that does not exist yet", got=f"{args.rrd} already there",
                            fix="choose another --rrd, or pass --overwrite to replace it")
    n = load_run(args.run)[2]["num_frames"]
    if (Path(args.run) / "metrics.json").exists():  # beside the recording it would be read as this run's
        from maskattn.metrics.run import load_metrics
        from maskattn.recon.runfiles import read_fused, read_trajectory

        try:
            load_metrics(args.run)
        except MaskAttnError:
            read_trajectory(args.run)  # a broken run file is the fault to name (and fix) first, not stale metrics
            read_fused(args.run)
            raise
    gt = read_tum(args.gt)[1] if args.gt else None
    masks = _masks_from(args.masks, n) if args.masks else None
    info = write_rrd(args.rrd, args.run, gt=gt, masks=masks, max_points=args.max_points, progress=_progress("frames"))
    print(f"wrote {args.rrd}: {info['frames']} frames, {info['chunks']} chunks, {info['fused_points']} fused points"
          + (f", masks ({info['masks']})" if info["masks"] else "") + f"; open it with: rerun {args.rrd}")
    if args.spawn:
        print(spawn_viewer(args.rrd))


def cmd_export(args) -> None:
    """All or nothing: every output is checked before any is written, and the GLB stays staged beside its
    path until the COLMAP model is complete, so a failure leaves every existing file as it was."""
    from contextlib import ExitStack

    from maskattn.atomic import atomic_path

    if not (args.glb or args.colmap):
        raise MaskAttnError("--glb FILE and / or --colmap DIR", got="neither", fix="say what to export")
    from maskattn.guards import check_apart

    check_apart([("--glb", args.glb), ("--colmap", args.colmap)], [("the run", args.run)])
    check_apart([("--glb", args.glb)], [("--colmap", args.colmap)])  # the COLMAP folder replaced would take it along
    taken = ([f"--glb {args.glb}"] if args.glb and Path(args.glb).exists() else []) + \
            ([f"--colmap {args.colmap}"] if args.colmap and Path(args.colmap).exists()
             and (not Path(args.colmap).is_dir() or any(Path(args.colmap).iterdir())) else [])
    if taken and not args.overwrite:
        raise MaskAttnError("export outputs that do not exist yet", got=f"{' and '.join(taken)} already there",
                            fix="choose other --glb / --colmap paths, or pass --overwrite to replace them")
    if args.colmap and Path(args.colmap).exists() and not Path(args.colmap).is_dir():
        raise MaskAttnError("--colmap a folder", got=f"{args.colmap}, which is a file", fix="choose another --colmap")
    if args.colmap and args.overwrite:
        from maskattn.atomic import check_replaceable
        from maskattn.recon.colmap import COLMAP_MARKER

        check_replaceable(args.colmap, COLMAP_MARKER)  # only an earlier export's COLMAP folder, never anything else
    lines = []
    with ExitStack() as stack:
        if args.glb:
            from maskattn.recon.glb import write_glb

            staged = stack.enter_context(atomic_path(args.glb))  # replaces --glb only when the block succeeds
            info = write_glb(staged, args.run, opencv=args.opencv)
            lines.append(f"wrote {args.glb}: {info['points']} points, {len(info['cameras'])} camera frustums")
        if args.colmap:
            from maskattn.recon.colmap import write_colmap

            info = write_colmap(args.colmap, args.run, max_points=args.max_points, overwrite=args.overwrite)
            lines.append(f"wrote {args.colmap}: {info['images']} images ({'with' if info['image_files'] else 'no'} "
                         f"image files), {info['cameras']} cameras, {info['points']} points")
    print("\n".join(lines))


class _Help(argparse.RawDescriptionHelpFormatter):
    """The module docstring as written, and each option's default after its help text (unless it says its own)."""

    def _get_help_string(self, action):
        text = action.help or ""
        shown = action.default is not None and action.default is not False and action.default != argparse.SUPPRESS
        if "default" not in text and shown and action.option_strings:
            text += " (default: %(default)s)"
        return text


def cmd_verify(args) -> int:
    import torch

    from maskattn import verify
    from maskattn.families import build

    for flag, value, least in (("--num-frames", args.num_frames, 1), ("--seeds", args.seeds, 1)):
        if value < least:
            raise MaskAttnError(f"{flag} >= {least}", got=str(value), fix=f"e.g. {flag} 2")
    if min(args.size) < 1:
        raise MaskAttnError("--size H W, both positive", got=" ".join(map(str, args.size)), fix="e.g. --size 56 70")
    if args.model == "standin":
        from maskattn.testing import TinyReconstructor

        model, run, P = TinyReconstructor(seed=args.seed), (lambda m, x: m(x)), 14
    else:
        fam = build(args.model, seed=args.seed)  # MaskAttnError saying how to make the code importable
        model, run, P = fam.model, fam.run, fam.patch_size
    H, W = args.size
    if H % P or W % P:
        raise MaskAttnError(f"--size multiples of the patch size {P}", got=f"{H} {W}")
    g = torch.Generator().manual_seed(args.seed)
    images = torch.rand(1, args.num_frames, 3, H, W, generator=g)
    masks = torch.zeros(1, args.num_frames, H, W, dtype=torch.bool)
    for s in range(0, args.num_frames, 2):  # a dynamic patch block in every other frame; the odd frames stay static
        y, x = int(torch.randint(0, H // P, (1,), generator=g)), int(torch.randint(0, W // P, (1,), generator=g))
        masks[0, s, y * P:(y + 1) * P, x * P:min(W, (x + 2) * P)] = True
    report = verify(model, images, masks, call=run, seeds=args.seeds, heads=args.heads)
    print(report.summary)
    print()
    print(report)
    if args.heads:  # with the heads kept clean, every output at static pixels must hold too
        return 0 if report.exact else 1
    return 0 if report.attention_exact and report.tokens_exact else 1


def cmd_segment(args) -> None:
    from maskattn.guards import check_apart
    from maskattn.segment import segment_video

    check_apart([("--out", args.out)], [("--frames", args.frames), ("--prompts", args.prompts),
                                        ("--checkpoint", args.checkpoint), ("--bpe", args.bpe)])
    info = segment_video(args.frames, args.prompts, args.out, model=args.model, checkpoint=args.checkpoint,
                         random_init=args.random_init, config=args.config, image_size=args.input_size, bpe=args.bpe,
                         device=args.device, precision=args.precision, seed=args.seed, overwrite=args.overwrite)
    out = Path(args.out)
    hands = ",".join(str(h) for h in info["hands"]) or "<hand ids>"
    print(f"segment ({args.model}{', random weights' if args.random_init else ''}): {info['frames']} frames of "
          f"{info['size'][0]}×{info['size'][1]}, tracks {info['tracks']}, hands {info['hands']}; wrote {out}")
    print(f"next: maskattn prior --instances {out / 'instances'} --hands {hands} --onsets {out / 'onsets.json'} "
          f"--frames {args.frames} --out <prior folder>")


def build_parser() -> argparse.ArgumentParser:
    from maskattn import __version__

    p = argparse.ArgumentParser(prog="maskattn", description=__doc__, formatter_class=_Help)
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
    s.add_argument("--out", required=True, help="the folder to write <mode>/, <mode>.safetensors, <mode>_sheet.png and, "
                   "with windows, instantaneous/ and footprint/ into (one mode per --out)")
    s.add_argument("--overwrite", action="store_true", help="replace the outputs of an earlier prior in --out, every "
                   "mode's (modes never mix in one --out)")
    s.set_defaults(func=cmd_prior)

    s = cmd("reconstruct", "chunked reconstruction under the masks, stitching, fusion")
    s.add_argument("--frames", help="a folder of frames (indexed by the number their names end in, without "
                   "gaps) or a video file (required unless --manifest)")
    s.add_argument("--masks", help="the prior for the variant: a folder of 0/255 PNGs naming the same frame numbers as "
                   "--frames, or a .safetensors stack (required unless --variant none)")
    s.add_argument("--model", default="da3", choices=("da3", "mapanything", "vggt", "pi3", "learned", "simulated",
                                                      "standin"),
                   help="da3 (the default: installed with maskattn) / mapanything / vggt / pi3: real networks, each "
                   "needing its weights (--checkpoint FILE) or --random-init (random weights: runs, meaningless "
                   "maps); mapanything, vggt, pi3 need their upstream code (MASKATTN_MAPANYTHING_PATH / "
                   "MASKATTN_VGGT_PATH / MASKATTN_PI3_PATH, see README); simulated: the chunk simulator replaying a "
                   "`maskattn synth` folder (not a model); standin: the random-weight stand-in network; "
                   "learned: the small network shipped with its weights (trained on synthetic rooms; maskattn/models/MODEL.md)")
    s.add_argument("--checkpoint", default=_MAPANYTHING_HUB,
                   help="model=mapanything: its checkpoint (default: facebook/map-anything); model=da3: a local "
                   "state-dict file; model=vggt / pi3: a local state dict of the full-size released model; "
                   "model=learned: weights written by `python -m maskattn.models.train` (default: the shipped ones)")
    s.add_argument("--random-init", action="store_true", help="model=da3 / vggt / pi3 / mapanything / learned: random weights, offline (for trials "
                   "and tests; vggt, pi3 and mapanything are built small; for every model a nominal pinhole (focal = frame width) stands in for "
                   "the camera random weights cannot predict; summary.json records checkpoint random-init and intrinsics_source nominal)")
    s.add_argument("--input-size", type=int, help="the network's input size: model=da3: the longer side it resizes "
                   "to (default 504, upstream's process_res); model=vggt: the input width (default 518, upstream's); "
                   "model=pi3: the input pixel limit (default 255000, upstream's); smaller runs faster")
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
    s.add_argument("--fps", type=float, default=30.0, help="frame rate (> 0) for the TUM timestamps")
    s.add_argument("--noise", type=float, default=0.5, help="simulator noise (model=simulated)")
    s.add_argument("--outliers", type=float, default=0.0, help="simulator outlier-frame fraction (model=simulated)")
    s.add_argument("--seed", type=int, default=0, help="seed of the simulator's noise (model=simulated) and of the "
                   "random weights (--random-init)")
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

    s = cmd("eval", "the paper's metrics for one run (Tables 2 and 3), ATE / RPE, fused map vs truth")
    s.add_argument("run", help="a run folder written by `maskattn reconstruct`")
    s.add_argument("--masks-instant", help="instantaneous evaluation masks (folder of PNGs or .safetensors)")
    s.add_argument("--masks-footprint", help="footprint evaluation masks")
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
    s.add_argument("--model", required=True, choices=["standin", "vggt", "pi3", "da3", "mapanything"],
                   help="the family to build small with random weights (GitHub-only code: see the README)")
    s.add_argument("--num-frames", type=int, default=3, help="views per forward (was --frames, deprecated)")
    s.add_argument("--frames", dest="num_frames", type=int, action=_Deprecated, new="--num-frames")
    s.add_argument("--size", type=int, nargs=2, default=[56, 70], metavar=("H", "W"), help="image size")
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
                   "(default auto: bf16 as SAM2's demo, fp16 on a GPU without bf16; fp16 needs CUDA)")
    s.add_argument("--seed", type=int, default=0, help="seed of the random weights (--random-init)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out, and start afresh "
                   "rather than continue an interrupted run into it (a rerun without it continues one: model=sam2)")
    s.set_defaults(func=cmd_segment)
    return p


def main(argv=None) -> int:
    from maskattn.quiet import quiet

    args = build_parser().parse_args(argv)
    try:
        with quiet(args.verbose):  # third-party chatter held back and counted (maskattn.quiet)
            rc = args.func(args)
    except MaskAttnError as err:
        print(f"maskattn {args.command}: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a path the checks could not foresee (permissions, a full disk, a vanished file)
        from maskattn.atomic import WRITE_ERRNOS, write_failed

        fault = (write_failed(err.filename, err) if err.errno in WRITE_ERRNOS and err.filename else
                 MaskAttnError("paths that can be read and written", got=str(err),
                               fix="check the path, its permissions and free space"))
        print(f"maskattn {args.command}: {fault}", file=sys.stderr)
        return 2
    return rc or 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
