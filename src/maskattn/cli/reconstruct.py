"""``maskattn reconstruct``: frames + prior → chunks → stitching → fusion → a run folder (one run or a manifest of runs).

Why one file: it is the one command's flow — check the options, take the folder's lock, decide the rerun (reuse,
refuse, or build beside and swap), run the pipeline, print its lines — and each step reads what the step before
decided about the same folder; the rules themselves live apart (``recon.rerun``, ``recon.runlock``, ``recon.pipeline``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.cli.args import _MAPANYTHING_HUB, _check_fps, _check_out, _read_json


def _masks_from(path, n):
    from maskattn.prior.io import read_prior_pngs, read_prior_safetensors

    p = Path(path)
    m = read_prior_safetensors(p) if p.suffix == ".safetensors" else read_prior_pngs(p)
    if len(m) != n:
        raise MaskAttnError(f"{n} masks, one per frame", got=f"{len(m)} in {path}")
    return m


def _simulated(args, src):
    from maskattn.testing import SimulatedReconstructor
    from maskattn.world.synthetic_io import open_synthetic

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
    if src.fps is None:
        src.fps = float(seq.fps)  # a folder of images records no rate; the synth folder records its clip's
    return SimulatedReconstructor(seq, noise=args.noise, outlier_fraction=args.outliers, seed=args.seed), seq.cam2world


def _real_models_hint() -> str:
    """The --model values that run on a real video here (their code importable), for an error's fix."""
    from maskattn.models.upstream import availability

    shipped = "--model learned (the small network shipped with its weights, trained on synthetic rooms only)"
    ready = [f for f in ("da3", "mapanything", "vggt", "pi3") if availability()[f] is None]
    if not ready:
        return (f"{shipped}, or --model standin (random weights, a smoke test); no other network is installed: "
                "`make demo` installs da3 (see README)")
    return f"{shipped}, or " + " or ".join(f"--model {f}" for f in ready) + " (--checkpoint FILE of its weights, or --random-init)"


def _paired_masks(args, src):
    from maskattn.frameindex import same_numbers
    from maskattn.prior.io import prior_png_numbers

    from maskattn.recon.plan.masksource import MaskSource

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
    if r.get("reused") or redo:  # of the chunks found saved: those reused, those recomputed; the rest were new
        saved = r.get("reused", 0) + len(redo)
        print(f"resume: reused {r.get('reused', 0)} of {saved} saved chunks, "
              f"recomputed {len(redo)} that differ" + (f", computed {fresh} new" if fresh else "")
              + f" ({summary['num_chunks']} chunks in all)")
        for x in redo[:10]:
            print(f"  chunk {x['chunk']}: {x['reason']}")


def _da3(args):
    """DA3 with random weights (--random-init), a local state dict of its da3-small architecture (--checkpoint FILE) or a
    release folder of any any-view preset (--checkpoint DIR: DepthAnything3.save_pretrained's)."""
    from maskattn.models.da3 import DA3Reconstructor
    from maskattn.models.upstream import build

    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    if not args.random_init and not ckpt:
        raise MaskAttnError("--model da3 (the default) with --checkpoint FILE (its weights) or --random-init (random "
                            "weights, for trials)", got="neither",
                            fix="pass --checkpoint a .safetensors / .pt state dict of DA3's da3-small network, or "
                                "--random-init; for a `maskattn synth` folder pass --model simulated")
    from maskattn.recon.offline import offline

    if ckpt and Path(ckpt).is_dir():  # a release folder (DepthAnything3.save_pretrained's): its preset, checked
        from maskattn.models.da3 import da3_from_folder

        model, _ = da3_from_folder(ckpt, seed=args.seed)
    else:
        with offline("da3 (da3-small)"):  # its code fetches nothing; the network stays closed all the same
            model = build("da3", seed=args.seed).model
    if ckpt and not Path(ckpt).is_dir():
        from maskattn.recon.weights import load_weights, read_weights

        load_weights(model, read_weights(ckpt, "da3", "da3-small"), family="da3", configuration="da3-small", path=ckpt)
    # random weights predict no usable camera: a nominal pinhole of the frames stands in (recorded in summary.json)
    size = {} if args.input_size is None else {"process_res": args.input_size}
    return DA3Reconstructor(model.eval(), checkpoint=ckpt or "random-init", heads=args.heads,
                            intrinsics=_camera(args, None if ckpt else "nominal"), placement=_placement(args), **size)


def _learned(args):
    """The learned model: its shipped weights, a retrained file (--checkpoint FILE) or untrained ones (--random-init)."""
    from maskattn.models.learned_reconstructor import learned_reconstructor

    placement = _placement(args)  # before reading the weights
    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    return learned_reconstructor(ckpt, random_init=args.random_init, seed=args.seed, heads=args.heads,
                                 intrinsics=_camera(args, None), placement=placement)


def _network(args, src):
    """VGGT / π³ (upstream checkouts): the small random-weight build (--random-init) or the full-size one with a local
    state dict (--checkpoint FILE) or save_pretrained folder (--checkpoint DIR); MaskAttnError naming MASKATTN_VGGT_PATH / MASKATTN_PI3_PATH when not importable."""
    from maskattn.models.networks import network_reconstructor

    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    if args.random_init == bool(ckpt):
        raise MaskAttnError(f"--model {args.model} with either --random-init (random weights, for trials) or "
                            "--checkpoint FILE", got="both" if ckpt else "neither",
                            fix=f"pass --random-init, or --checkpoint the released {args.model} weights (.safetensors / .pt, or "
                                "the folder of config.json + model.safetensors its save_pretrained writes)")
    # random weights predict no usable camera: a nominal pinhole of the frames stands in (recorded in summary.json)
    return network_reconstructor(args.model, checkpoint=ckpt, seed=args.seed, heads=args.heads,
                                 input_size=args.input_size, intrinsics=_camera(args, None if ckpt else "nominal"),
                                 placement=_placement(args))


def _camera(args, default):
    """The ``intrinsics=`` for a network reconstructor: ``--intrinsics`` (``"nominal"``, or the (3, 3) K of
    ``FX FY CX CY`` in pixels of the frames) when given, else ``default`` (``"nominal"`` for --random-init, whose
    weights predict no usable camera; ``None``: the family's own cameras)."""
    given = getattr(args, "intrinsics", None)
    if given is None:
        return default
    if given == ["nominal"]:
        return "nominal"
    expected = "--intrinsics nominal, or FX FY CX CY (the frames' pinhole, in pixels of the frames)"
    if len(given) != 4:
        raise MaskAttnError(expected, got="--intrinsics " + " ".join(given), fix="e.g. --intrinsics 525 525 319.5 239.5")
    try:
        fx, fy, cx, cy = (float(v) for v in given)
    except ValueError:
        raise MaskAttnError(expected, got="--intrinsics " + " ".join(given),
                            fix="four numbers, or the one word nominal") from None
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise MaskAttnError(expected + " with finite values and positive focal lengths",
                            got="--intrinsics " + " ".join(given), fix="e.g. --intrinsics 525 525 319.5 239.5")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _check_intrinsics(args, src) -> None:
    """``--intrinsics`` only for a network model, and a principal point inside the frames (values in pixels of the
    frames, not normalised ones)."""
    if getattr(args, "intrinsics", None) is None:
        return
    if args.model in ("simulated", "standin"):
        raise MaskAttnError("--intrinsics only with a network --model (da3, mapanything, vggt, pi3, learned, the "
                            "pointmap families)", got=f"--model {args.model} (" + (
                                "no network: it replays the synthetic cameras)" if args.model == "simulated"
                                else "its fixed pinhole)"), fix="drop --intrinsics")
    K = _camera(args, None)
    if isinstance(K, np.ndarray):
        H, W = src.size
        if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
            raise MaskAttnError(f"--intrinsics CX CY inside the frames ({W} x {H} pixels)",
                                got=f"cx={K[0, 2]:g}, cy={K[1, 2]:g}",
                                fix="give FX FY CX CY in pixels of the frames (not normalised by their size)")


_ALIGNED = ("dust3r", "mast3r", "monst3r")  # --align-iters: their global alignment's iterations


def _pointmap_family(args):
    """DUSt3R, MASt3R, MonST3R, Fast3R, CUT3R, StreamVGGT, Spann3R (upstream checkouts): their small random-weight
    builds (--random-init), a nominal pinhole standing in for the camera random weights cannot predict, or their
    released weights (--checkpoint FILE / DIR, the formats maskattn.models.releases reads), with their own cameras."""
    from maskattn.models.pointmaps import reconstructor

    ckpt = None if args.checkpoint == _MAPANYTHING_HUB else args.checkpoint
    if args.random_init == bool(ckpt):
        raise MaskAttnError(f"--model {args.model} with either --random-init (its small random-weight build) or "
                            "--checkpoint (its released weights)", got="both" if ckpt else "neither",
                            fix="pass --random-init, or --checkpoint the release (docs/MODELS.md, '--checkpoint')")
    size = {} if args.input_size is None else {"input_size": args.input_size}
    if args.model in _ALIGNED:  # the pairwise families: upstream's global alignment of the chunk's pairs
        size["niter"] = 300 if args.align_iters is None else args.align_iters
    placement = _placement(args)  # before reading the weights
    return reconstructor(args.model, checkpoint=ckpt, seed=args.seed, heads=args.heads,
                         intrinsics=_camera(args, "nominal" if args.random_init else None), placement=placement,
                         **size)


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
    from maskattn.recon.plan.chunks import plan_chunks
    from maskattn.recon.plan.frames import FrameSource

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
        check_apart([("--out", r.out)], inputs + [("the --out of another run", o.out) for o in runs if o is not r])
        check_not_inside_a_run(r.out)


def _reconstruct_one(args, executor) -> None:
    """One run, by the rerun rule (``maskattn.recon.rerun``): into a new or empty folder, or one this command wrote
    with the same options (it resumes; a complete run that comes out the same is kept as it is); other options are
    refused unless ``--overwrite``, and then, as for any folder holding a complete run, the new run is built beside
    it and swapped in only once complete."""
    from maskattn.recon import rerun
    from maskattn.recon.runlock import run_lock

    _check_fps(args.fps)
    _check_out(args.out)
    _recon_apart([args])
    out = Path(args.out)
    options = run_options(args)
    plan = rerun.decide(out, options, overwrite=getattr(args, "overwrite", False), resume=not args.no_resume)
    with run_lock(plan.target):  # one writer per folder, from before the model loads until summary.json is final
        rerun.start(plan, options)
        try:
            summary = _reconstruct_locked(args, executor, plan.target, options)
        except BaseException:
            rerun.clean_up(plan)  # a run refused before it saved anything leaves no trace
            raise
    rerun.finish(plan, summary)


_NOT_OPTIONS = frozenset({"func", "parser", "manifest", "executor", "address", "cpus_per_task", "gpus_per_task",
                          "no_resume", "overwrite", "verbose", "out", "command", "cmd"})
_PATHS = ("frames", "masks", "gt", "synthetic")


def run_options(args) -> dict:
    """The options that shape a run, as recorded in its folder (paths resolved): a rerun with other ones is refused
    unless ``--overwrite``. Where it runs (executor, address, resources) and ``--no-resume`` are not among them."""
    out = {}
    for key, value in sorted(vars(args).items()):
        if key == "intrinsics":  # a list of words; absent: not recorded, so folders written before it still resume
            if value is None:
                continue
            value = " ".join(value)
        if key in _NOT_OPTIONS or key.startswith("_") or not isinstance(value, (bool, int, float, str, type(None))):
            continue
        if key in _PATHS and value is not None:
            value = str(Path(value).resolve())
        if key == "checkpoint" and value is not None and Path(value).exists():
            value = str(Path(value).resolve())
        out[key] = value
    return out


def _reconstruct_locked(args, executor, out: Path | None = None, options: dict | None = None) -> dict:
    from maskattn.recon.plan.frames import FrameSource
    from maskattn.recon.pipeline import run_pipeline
    from maskattn.recon.stitching.sequential import transitions_line
    from maskattn.testing import StandinReconstructor

    from maskattn.models.pointmaps import FAMILIES as POINTMAP_FAMILIES

    if args.input_size is not None and args.model not in ("vggt", "pi3", "da3") + POINTMAP_FAMILIES:
        raise MaskAttnError("--input-size only with --model da3, vggt, pi3 or a pointmap family", got=f"--model {args.model}",
                            fix="drop --input-size")
    align_iters = getattr(args, "align_iters", None)
    if align_iters is not None and args.model not in _ALIGNED:
        raise MaskAttnError("--align-iters only with --model dust3r, mast3r or monst3r (their global alignment)",
                            got=f"--model {args.model}", fix="drop --align-iters")
    if align_iters is not None and align_iters < 1:
        raise MaskAttnError("--align-iters >= 1", got=str(align_iters), fix="e.g. --align-iters 300 (upstream's)")
    if args.input_size is not None and args.input_size < 14:
        raise MaskAttnError("--input-size >= 14 (one patch)", got=str(args.input_size), fix="e.g. --input-size 252")
    src = FrameSource(args.frames)
    _check_intrinsics(args, src)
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
    elif args.model in POINTMAP_FAMILIES:
        recon = _pointmap_family(args)
    elif args.random_init:  # MapAnything's own code built small from its hydra configs, random weights
        from maskattn.models.mapanything import MapAnythingReconstructor
        from maskattn.models.upstream import build

        if args.checkpoint != _MAPANYTHING_HUB:
            raise MaskAttnError("--model mapanything with either --random-init or --checkpoint", got="both",
                                fix="drop one of them")
        recon = MapAnythingReconstructor(build("mapanything", seed=args.seed).model.eval(), checkpoint="random-init",
                                         heads=args.heads, intrinsics=_camera(args, "nominal"),
                                         placement=_placement(args))
    else:
        from maskattn.models.mapanything import MapAnythingReconstructor, mapanything_from_folder

        placement = _placement(args)  # before reading the weights
        # never from_pretrained: its config may name a pickle that MapAnything's constructor would unpickle, or
        # fetch code and weights; mapanything_from_folder checks the config and builds with the network closed
        recon = MapAnythingReconstructor(mapanything_from_folder(args.checkpoint),
                                         checkpoint=args.checkpoint, heads=args.heads,
                                         intrinsics=_camera(args, None), placement=placement)
    if args.gt:
        from maskattn.io.tum import read_tum

        gt = read_tum(args.gt)[1]
        if len(gt) != len(src):
            raise MaskAttnError(f"--gt with one pose per frame ({len(src)})", got=f"{len(gt)} poses in {args.gt}",
                                fix="give the ground-truth trajectory of this very video")
    masks = _paired_masks(args, src) if args.masks else None
    out = Path(args.out) if out is None else Path(out)
    res = run_pipeline(recon, src, chunk=args.chunk, overlap=args.overlap, stride=args.stride, variant=args.variant,
                       masks=masks, stitch_method=args.stitch, out_dir=out, gt=gt,
                       fps=args.fps if args.fps is not None else src.fps,  # a video's own rate; None: assumed, said
                       resume=not args.no_resume, voxel=args.voxel, conf_quantile=args.conf_quantile,
                       executor=executor)
    if gt is not None:
        from maskattn.metrics import ate

        res.summary["ate_sim3"] = ate(res.stitched.cam2world, np.asarray(gt)[res.stitched.frames], "sim3")
    if options is not None:
        res.summary["options"] = options
    if gt is not None or options is not None:
        from maskattn.recon.runfiles import write_summary

        write_summary(out, res.summary)
    tr = res.stitched.transitions
    _report_resume(res.summary, not args.no_resume)
    if res.summary.get("retired_metrics"):
        print(f"removed {' and '.join(res.summary['retired_metrics'])} of the run this one replaced: "
              f"evaluate it again with `maskattn eval {args.out}`")
    print(f"{res.summary['num_chunks']} chunk{'s' if res.summary['num_chunks'] != 1 else ''}, {len(res.stitched.frames)} "
          f"frames, {len(res.fusion)} fused points → {args.out}")
    if tr:
        print(f"overlap centre RMSE before → after: {np.mean([t.rmse_before for t in tr]):.4g} → "
              f"{np.mean([t.rmse_after for t in tr]):.4g}; {transitions_line(tr)}")
    if "ate_sim3" in res.summary:
        print(f"ATE (Sim(3)-aligned) RMSE: {res.summary['ate_sim3']['rmse']:.4g}")
    return res.summary
