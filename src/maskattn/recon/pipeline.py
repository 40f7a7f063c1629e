"""The whole of Module B on a video: chunks → reconstructor per chunk (under a variant) → stitch → fuse → files.

Streaming, so memory is O(chunk) however long the video: each chunk's frames and prior slice are read
(``FrameSource``, ``MaskSource`` or arrays), it is reconstructed, saved (``maskattn.recon.chunkfile``) and
released; stitching then reads only the overlap frames of neighbouring chunks (and, for ``graph``, each
chunk's depth once), fusion reads one chunk at a time, and the run keeps a ``ChunkHandle`` per chunk.
Every later stage reads the saved chunks, so a fresh run and a resumed one compute from the same values.

Why one file: the stages hand each other one run's state in order (the plan, the saved chunks and their digests,
the stitched poses, the fused map, the summary that seals them), and a run's integrity rests on that order; each
stage's mechanism lives apart (``plan``, ``stitching``, ``fusion``, ``chunkfile``).

Example::

    >>> import tempfile
    >>> from maskattn.testing import synthetic_sequence
    >>> from maskattn.testing import SimulatedReconstructor
    >>> seq = synthetic_sequence(20, (24, 32), motion="walk")
    >>> res = run_pipeline(SimulatedReconstructor(seq, noise=0), seq.rgb, chunk=10, overlap=5, variant="none",
    ...                    out_dir=tempfile.mkdtemp(), stitch_method="centers", gt=seq.cam2world, progress=False)
    >>> from maskattn.metrics import ate
    >>> ate(res.stitched.cam2world, seq.cam2world[res.stitched.frames])["rmse"] < 1e-6
    True
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.recon import chunkstore
from maskattn.io import jsonfile
from maskattn.io import ply
from maskattn.io import posefile
from maskattn.io import tum
from maskattn.recon.chunkfile import CHUNK_FORMAT, DIGEST_KEY, ChunkHandle, check_run_chunks
from maskattn.recon.plan.chunks import check_plan, plan_chunks
from maskattn.recon.fusion.voxel import VoxelFusion, default_voxel
from maskattn.recon.fusion.runs import VoxelRuns
from maskattn.recon.protocol import VARIANTS
from maskattn.recon.stitching.sequential import METHODS
from maskattn.recon.stitching.dispatch import stitch
from maskattn.signals import ASSUMED_FPS, emit, frame_rate_assumed, run_checks, single_chunk

__all__ = ["run_pipeline", "reconstruct_chunks", "check_stitchable", "RunResult", "load_run", "fuse_streaming"]


@dataclass
class RunResult:
    """What ``run_pipeline`` made: ``outputs`` one lazy ``ChunkHandle`` per chunk (``.load()`` reads one),
    ``stitched`` the ``StitchResult``, ``fusion`` the ``VoxelFusion`` (``len``, ``result()``, ``points()``;
    a large map keeps its sorted voxel runs in ``out_dir/.fusion-runs-*`` until it is collected or
    ``fusion.close()``), ``out_dir`` and ``summary``."""

    outputs: list
    stitched: object
    fusion: object
    out_dir: Path
    summary: dict


FUSION_VOXELS = 1 << 20  # the least fused voxels held in memory (64 MB of sums); the rest wait in sorted runs on disk


def fusion_budget(chunk: int, size) -> int:
    """Fused voxels held in memory while fusing: a quarter of one chunk's pixels, at least ``FUSION_VOXELS``.

    A voxel's exact sums take 64 B and a merge may hold twice the budget, so fusion holds about what one
    chunk's outputs take (≈ 23 B per pixel) — memory O(chunk) whatever the video's length or the map's
    size; voxels beyond it wait in sorted runs on disk."""
    return max(FUSION_VOXELS, int(chunk) * int(size[0]) * int(size[1]) // 4)


def _progress(enabled: bool, desc: str):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return lambda it: tqdm(it, desc=desc, leave=False)


def _frames(source, idx):
    if hasattr(source, "stack"):
        return source.stack(idx)
    return np.asarray(source)[idx]


def _file_frames(source):
    """The ``FrameSource`` when frames come from files a later reader can open again, else None."""
    from maskattn.recon.plan.frames import FrameSource

    return source if isinstance(source, FrameSource) else None


def check_stitchable(chunks, method: str, dynamic=None) -> None:
    """Every precondition of ``stitch`` that the plan and the prior decide, checked before any chunk runs.

    Consecutive chunks share >= 3 frames (``check_plan``); the method exists; for ``dense`` / ``graph``
    every overlap has at least 3 pixels the prior calls static (their correspondences come from there).
    """
    if method not in METHODS:
        raise MaskAttnError(f"stitch method in {METHODS}", got=repr(method))
    check_plan(chunks)
    if method == "centers" or dynamic is None:
        return
    for c in range(1, len(chunks)):
        shared = np.intersect1d(chunks[c - 1], chunks[c])
        static = int((~np.asarray(dynamic[shared], bool)).sum())  # a MaskSource reads just these frames
        if static < 3:
            raise MaskAttnError(f"static pixels in the overlap of chunks {c - 1} and {c} for stitch={method!r}",
                                got=f"{static} static pixels in frames {shared[0]}..{shared[-1]} (the prior masks them all)",
                                fix="check the prior on those frames, or stitch on camera centres (--stitch centers)")


def _infer(shared, job):
    """One chunk's inference, wherever the executor runs it: ``(c, provenance, output, images or None)``."""
    reconstructor, suppression = shared
    c, idx, images, m, wanted, echo = job
    out = reconstructor(idx, images, m, suppression)
    if tuple(out.size) != tuple(images.shape[1:3]) or not np.array_equal(out.frames, idx):
        raise MaskAttnError(f"chunk {c}'s outputs for its frames {int(idx[0])}..{int(idx[-1])} at their resolution "
                            f"{tuple(images.shape[1:3])} (stitching, fusion and the prior work per frame pixel)",
                            got=f"{getattr(reconstructor, 'name', type(reconstructor).__name__)} returned frames "
                                f"{int(out.frames[0])}..{int(out.frames[-1])} at {tuple(out.size)}",
                            fix="bring the network's outputs back to the frames' pixels (resize, and undo its crop / "
                                "padding, as DA3Reconstructor or VGGTReconstructor do)")
    return c, wanted, out, (images if echo else None)


def reconstruct_chunks(reconstructor, source, chunks, *, suppression="none", masks=None, out_dir=None,
                       resume: bool = True, progress: bool = True, variant: str | None = None, report=None,
                       executor=None, frame_digests: dict | None = None) -> list:
    """Run ``reconstructor`` on each chunk; with ``out_dir``, save each chunk's raw outputs with their provenance.

    Without ``out_dir`` the outputs are returned in memory. With it, each chunk is saved and released at once
    and a lazy ``ChunkHandle`` per chunk is returned (memory O(chunk)); ``masks`` may then be a ``MaskSource``.
    On resume a saved chunk is reused only when its provenance (reconstructor identity and parameters,
    variant, suppression, frame indices, digests of the chunk's frames and mask slices) matches this call
    in full and its file has this version's format; otherwise it is recomputed. ``report``: an optional
    dict that receives ``{"reused": n, "recomputed": [{"chunk": c, "reason": …}]}``. ``executor``: where the
    chunks that must be computed run (``maskattn.recon.executors``; default here, one after the other);
    this process reads every chunk's frames and masks, decides reuse and writes every file, so the run
    folder is the same whichever executor computed it. ``frame_digests``: an optional dict that receives
    ``{frame index: SHA-256 of the frame as read}`` for every frame a chunk reads (``frames_digest``).
    """
    from maskattn.recon.executors import SequentialExecutor
    from maskattn.recon.provenance import array_digest, chunk_provenance, compare, reconstructor_identity

    executor = SequentialExecutor() if executor is None else executor
    reused, recomputed, decided = 0, [], {}
    record = {} if out_dir is None else read_chunk_record(out_dir)
    identity = reconstructor_identity(reconstructor) if out_dir is not None else None
    files = _file_frames(source)
    echo = files is not None and isinstance(executor, SequentialExecutor)  # the frames are at hand: no re-read

    def path_of(c):
        return None if out_dir is None else Path(out_dir) / "chunks" / f"chunk_{c:03d}.safetensors"

    def jobs():  # lazy: the executor pulls a chunk's frames only when it has room for it
        nonlocal reused
        for c, idx in enumerate(chunks):
            idx = np.asarray(idx)
            path = path_of(c)
            images = _frames(source, idx)
            if frame_digests is not None:
                for k, frame in zip(idx.tolist(), images):
                    if k not in frame_digests:  # a frame two chunks share is read the same way twice
                        frame_digests[k] = array_digest(frame)
            m = None if masks is None else np.asarray(masks[idx], bool)
            wanted = None if path is None else chunk_provenance(reconstructor, idx, images, m, suppression, variant, identity)
            if path is not None and resume and path.exists():
                try:
                    saved = ChunkHandle(path, files)
                    diffs = compare(saved.provenance, wanted)
                    if record.get(path.name) != saved.meta.get(DIGEST_KEY):  # bound to this run, not just to itself
                        diffs.append(f"its digest is not the one this run recorded for it in {CHUNK_RECORD} (a chunk "
                                     "of another run, or edited after it was written)")
                    if saved.format != CHUNK_FORMAT:
                        diffs.append(f"chunk file format {saved.format} (points stored) → {CHUNK_FORMAT} (compact)")
                    elif saved.digest_ok is None:
                        diffs.append("no content digest recorded (written by an older maskattn)")
                except MaskAttnError as err:
                    diffs = [f"unreadable ({err.got})"]
                if not diffs:
                    if np.array_equal(saved.frames, idx):
                        decided[c] = saved
                        reused += 1
                        continue
                    diffs = ["frames stored in the file differ"]
                recomputed.append({"chunk": c, "reason": "; ".join(diffs[:4]) + (f"; +{len(diffs) - 4} more" if len(diffs) > 4 else "")})
            elif path is not None and resume:
                recomputed.append({"chunk": c, "reason": "not saved yet"})
            yield c, idx, images, m, wanted, echo
            del images, m

    from maskattn import interrupt

    if out_dir is not None and resume:
        interrupt.resumable()  # each chunk is saved as it comes and reused by a rerun
    results = executor.map(_infer, (reconstructor, suppression), jobs())
    outputs, pending = [], None
    wrap = _progress(progress, "chunks") or (lambda it: it)
    for c in wrap(range(len(chunks))):
        if c not in decided and pending is None:
            pending = next(results, None)  # the generator decides every chunk before the one it yields
        if c in decided:
            outputs.append(decided.pop(c))
            interrupt.note("chunk", c + 1, len(chunks))
            continue
        done, wanted, out, images = pending
        pending = None
        if done != c:  # pragma: no cover - an executor that broke the job order
            raise MaskAttnError(f"chunk {c} from the executor", got=f"chunk {done}", fix="report this as a bug")
        path = path_of(c)
        if path is not None:
            if files is not None and images is None:
                images = _frames(source, np.asarray(chunks[c]))
            chunkstore.save_chunk(path, out, wanted, images if files is not None else None)
            out = ChunkHandle(path, files)  # every later stage reads what was saved: fresh run = resumed run
            record[path.name] = out.meta[DIGEST_KEY]
            write_chunk_record(out_dir, record)
        outputs.append(out)
        interrupt.note("chunk", c + 1, len(chunks))
        del images
    if report is not None:
        report.update({"reused": reused, "recomputed": recomputed})
    return outputs


CHUNK_RECORD = "chunks/digests.json"  # {chunk file name: the content digest this run wrote it with}


def read_chunk_record(out_dir) -> dict:
    """The digests of the chunks this run folder's writer saved (``CHUNK_RECORD``); {} when none is readable: then
    no saved chunk is reused (a chunk file alone, however self-consistent, is not proof it belongs to this run)."""
    import json

    try:
        data = json.loads((Path(out_dir) / CHUNK_RECORD).read_text())
    except (OSError, ValueError):
        return {}
    return {k: v for k, v in data.items() if isinstance(k, str) and isinstance(v, str)} if isinstance(data, dict) else {}


def write_chunk_record(out_dir, record: dict) -> None:
    jsonfile.write_json(Path(out_dir) / CHUNK_RECORD, dict(sorted(record.items())))


def fuse_streaming(outputs, sims, *, voxel: float | None = None, conf_quantile: float = 0.1, dynamic=None,
                   progress=None, spill_dir=None, memory_voxels: int = FUSION_VOXELS, report=None):
    """``maskattn.recon.fusion.voxel.fuse_chunks`` reading one chunk at a time (``outputs``: ``ChunkOutput``s or
    ``ChunkHandle``s; ``dynamic``: an array or a ``MaskSource``, read per chunk): the same points, voxels and
    colours. Returns the ``VoxelFusion`` (``result()``, ``blocks()``, ``len``). In memory one chunk plus
    the voxel grid — or, with ``spill_dir``, plus at most ``memory_voxels`` voxels, the rest in sorted runs
    on disk there (``VoxelFusion``), so memory does not grow with the map. ``report``: an optional dict that
    receives ``dynamic_fraction``, the mean share of dynamic pixels over the frames read (with ``dynamic``)."""
    if len(outputs) != len(sims):
        raise MaskAttnError("one Sim(3) per chunk", got=f"{len(sims)} for {len(outputs)} chunks")
    if not len(outputs):
        raise MaskAttnError("at least one chunk to fuse", got="none")
    fusion = None
    items = list(zip(outputs, sims))
    seen, dyn_sum = set(), 0.0  # the prior's dynamic share, each frame counted once (overlaps are read twice)
    for handle, sim in (items if progress is None else progress(items)):
        out = handle.load()
        if fusion is None:
            fusion = VoxelFusion(default_voxel(out) if voxel is None else voxel, conf_quantile=conf_quantile,
                                 spill_dir=spill_dir, memory_voxels=memory_voxels)
        d = None if dynamic is None else np.asarray(dynamic[out.frames], bool)
        if d is not None:
            new = [k for k, f in enumerate(out.frames.tolist()) if f not in seen]
            seen.update(out.frames.tolist())
            dyn_sum += float(d[new].mean(axis=(1, 2)).sum()) if new else 0.0
        fusion.add_chunk(out, sim, dynamic=d)
        del out  # the chunk's maps go before the next one is read
    if report is not None and seen:
        report["dynamic_fraction"] = dyn_sum / len(seen)
    return fusion


def run_pipeline(reconstructor, source, *, chunk: int, overlap: int, stride: int = 1, variant: str = "cumulative",
                 masks=None, stitch_method: str = "dense", out_dir, gt=None, fps: float | None = 30.0, voxel=None,
                 conf_quantile: float = 0.1, resume: bool = True, progress: bool = True, plots: bool = True,
                 executor=None) -> RunResult:
    """Reconstruct a whole sequence and write the run folder, in memory O(chunk) (module docstring).

    ``source``: frames (N, H, W, 3) uint8 or a ``FrameSource``; ``masks``: the prior (N, H, W) bool or a
    ``MaskSource`` that goes with ``variant`` (required unless ``"none"``; the baseline uses no prior
    anywhere); ``gt``: optional ground-truth cam2world (N, 4, 4) for ATE / RPE in the summary; ``voxel`` /
    ``conf_quantile``: see ``fuse_chunks``; ``fps``: the TUM timestamps' frame rate (None: the frames record none,
    so ``ASSUMED_FPS`` is used and a ``frame_rate_assumed`` warning says so). Writes ``chunks/``, ``trajectory.txt`` (TUM),
    ``trajectory.safetensors``, ``fused.ply``, ``summary.json`` and, with matplotlib, ``overlaps.png`` and
    ``trajectory.png``; first it removes the metrics.json and reprojection.png of an earlier ``maskattn eval``
    of the folder (they describe the run this one replaces). ``executor``: where chunk inference runs (``reconstruct_chunks``; e.g. a
    ``RayExecutor``); the files are the same whichever runs it. The folder is locked while it is written
    (``maskattn.recon.runlock``): a second writer is refused at once, and readers refuse it until it is done.
    """
    if variant not in VARIANTS:
        raise MaskAttnError(f"variant in {tuple(VARIANTS)}", got=repr(variant))
    suppression, _ = VARIANTS[variant]
    n = len(source)
    if masks is not None and len(masks) != n:
        raise MaskAttnError("one mask per frame", got=f"{len(masks)} masks for {n} frames",
                            fix="build the prior over the same frames as the video")
    if suppression != "none" and masks is None:
        raise MaskAttnError(f"masks (the dynamic prior) for variant {variant!r}", got="None")
    if not 0 <= conf_quantile < 1:
        raise MaskAttnError("conf_quantile in [0, 1): the share of each chunk's least confident points to drop",
                            got=repr(conf_quantile), fix="e.g. 0.1 (the default), or 0 to keep every point")
    if voxel is not None and not voxel > 0:
        raise MaskAttnError("a positive voxel size in the units of chunk 0", got=repr(voxel),
                            fix="leave it out for 1/200 of the first chunk's median depth")
    prior = None if suppression == "none" else (masks if hasattr(masks, "check") else np.asarray(masks, bool))
    assumed = frame_rate_assumed(fps)  # fps=None: frames that record no rate; ASSUMED_FPS, said and kept with the run
    fps = ASSUMED_FPS if fps is None else fps
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating)) or not np.isfinite(fps) or fps <= 0:
        raise MaskAttnError("fps > 0 (TUM timestamps are frame / fps)", got=repr(fps), fix="pass the video's frame rate, e.g. --fps 30")
    if gt is not None and len(gt) < n:
        raise MaskAttnError(f"a ground-truth pose for each of the {n} frames", got=f"{len(gt)} poses",
                            fix="give the ground truth of this very video (or leave --gt out)")
    chunks = plan_chunks(n, chunk, overlap, stride)
    planned = single_chunk(chunks, chunk, overlap) + assumed
    emit(planned)  # said before the forward, and kept with the run's other warnings
    if prior is not None and hasattr(prior, "check"):
        prior.check()  # one size for every mask, from the headers
    check_stitchable(chunks, stitch_method, prior)  # before any chunk runs, and before anything is written
    if hasattr(reconstructor, "check_chunks"):  # what a family refuses of this plan (CUT3R's gated streams), said now
        reconstructor.check_chunks(chunks, suppression)
    if hasattr(source, "check"):
        source.check()  # one resolution for every frame (stitching needs it), from the headers
    from maskattn.recon.runlock import run_lock

    out_dir = Path(out_dir)
    with run_lock(out_dir):  # the folder is made and locked once every argument has been checked
        return _write_run(reconstructor, source, chunks, n=n, chunk=chunk, overlap=overlap, stride=stride,
                          variant=variant, suppression=suppression, prior=prior, stitch_method=stitch_method,
                          out_dir=out_dir, gt=gt, fps=fps, voxel=voxel, conf_quantile=conf_quantile, resume=resume,
                          progress=progress, plots=plots, executor=executor, planned=planned)


def _write_run(reconstructor, source, chunks, *, n, chunk, overlap, stride, variant, suppression, prior,
               stitch_method, out_dir: Path, gt, fps, voxel, conf_quantile, resume, progress, plots,
               executor, planned) -> RunResult:
    """``run_pipeline`` after its checks, under the folder's writer lock."""
    from maskattn.recon.runfiles import retire_metrics
    from maskattn.recon.provenance import frames_digest

    retired = retire_metrics(out_dir)  # the metrics of the run this one replaces must not read as its own
    t0 = time.perf_counter()
    resumed, read = {}, {}
    outputs = reconstruct_chunks(reconstructor, source, chunks, suppression=suppression, masks=prior,
                                 out_dir=out_dir, resume=resume, progress=progress, variant=variant, report=resumed,
                                 executor=executor, frame_digests=read)
    t1 = time.perf_counter()
    stitched = stitch(outputs, method=stitch_method, dynamic=prior)
    t2 = time.perf_counter()
    # the voxels beyond a budget of about one chunk wait in sorted runs in the run folder and are merged into the PLY
    # slab by slab: memory stays flat however much of the scene the video covers
    VoxelRuns.remove_stale(out_dir)  # what a killed earlier run into this folder left
    budget = fusion_budget(chunk, outputs[0].size)
    fused_report: dict = {}
    fusion = fuse_streaming(outputs, stitched.sims, voxel=voxel, conf_quantile=conf_quantile, dynamic=prior,
                            progress=_progress(progress, "fusion"), spill_dir=out_dir,
                            memory_voxels=budget, report=fused_report)
    ply.write_ply_blocks(out_dir / "fused.ply", ((p, c) for p, c, _ in fusion.blocks()))
    t3 = time.perf_counter()
    tum.write_tum(out_dir / "trajectory.txt", stitched.cam2world, stitched.frames / fps)
    posefile.write_poses(out_dir / "trajectory.safetensors", stitched.cam2world, stitched.frames)
    files = _file_frames(source)
    summary = {"variant": variant, "suppression": suppression, "heads": bool(getattr(reconstructor, "heads", False)),
               "reconstructor": getattr(reconstructor, "name", "custom"),
               "checkpoint": getattr(reconstructor, "checkpoint", None),
               "intrinsics_source": getattr(reconstructor, "intrinsics_source", None),
               "state_across_chunks": getattr(reconstructor, "state_across_chunks", None),
               "is_network": bool(getattr(reconstructor, "is_network", True)), "chunk": chunk, "overlap": overlap,
               "stride": stride, "num_frames": n, "num_chunks": len(chunks), "fps": fps,
               "chunks": [c.tolist() for c in chunks], "fused_points": len(fusion), "points_in": fusion.points_in,
               "voxel": fusion.voxel, "conf_quantile": conf_quantile,
               "fusion_spill": {"runs": fusion.spilled, "bytes": fusion.spilled_bytes, "memory_voxels": budget},
               "seconds": {"reconstruct": t1 - t0, "stitch": t2 - t1, "fuse": t3 - t2},
               "stitch": stitched.summary(), "resume": resumed, "retired_metrics": retired,
               "executor": (executor.describe() if executor is not None else {"executor": "sequential"}),
               "frames": None if files is None else str(files.path.resolve()),
               "frames_sha256": frames_digest(read),  # which frames were read: runs of one video share it
               "chunk_bytes": int(sum((out_dir / "chunks" / f"chunk_{c:03d}.safetensors").stat().st_size
                                      for c in range(len(chunks))))}
    summary["warnings"] = planned + run_checks(dynamic_fraction=fused_report.get("dynamic_fraction"), fused_points=len(fusion),
                                     points_in=fusion.points_in, scales=[float(sm[0]) for sm in stitched.sims])
    emit(summary["warnings"][len(planned):])  # the plan's warnings were said already
    if plots:
        try:
            from maskattn.recon.plots import plot_overlaps, plot_trajectory

            plot_overlaps(out_dir / "overlaps.png", outputs, stitched)
            plot_trajectory(out_dir / "trajectory.png", stitched, gt, outputs=outputs)
        except ImportError:  # matplotlib is optional
            pass
    from maskattn.recon.runfiles import file_sha256, write_summary

    # the run as one signed whole: every file a reader reads, by digest and in order, sealed with run_sha256
    summary["files"] = {"chunks": [h.meta[DIGEST_KEY] for h in outputs],
                        **{name: file_sha256(out_dir / name) for name in ("trajectory.safetensors", "trajectory.txt",
                                                                          "fused.ply")}}
    summary["masks_sha256"] = frames_digest({c: (h.provenance or {}).get("masks_sha256") for c, h in enumerate(outputs)})
    write_summary(out_dir, summary)
    return RunResult(outputs, stitched, fusion, out_dir, summary)


def load_run(run_dir, lazy: bool = False):
    """(chunk outputs, chunk → global Sim(3)s, summary) of a run folder written by ``run_pipeline``.

    ``lazy``: ``ChunkHandle``s instead of loaded ``ChunkOutput``s. Colours that were not stored are read from
    the frames folder the summary names; where it is gone those chunks load without colours (with a warning).
    """
    import warnings

    from maskattn.recon.runfiles import read_summary

    run_dir = Path(run_dir)
    summary = read_summary(run_dir)  # checked, and refused while a reconstruct writes the folder
    frames = None
    if summary.get("frames"):
        from maskattn.recon.plan.frames import FrameSource

        try:
            frames = FrameSource(summary["frames"])
        except MaskAttnError:
            frames = None
    from maskattn.recon.runfiles import check_chunk, check_unchanged

    handles = [ChunkHandle(run_dir / "chunks" / f"chunk_{c:03d}.safetensors", frames) for c in range(summary["num_chunks"])]
    check_run_chunks(handles)  # each checked against its digest as it opened; together, one run's settings
    for c, h in enumerate(handles):
        check_chunk(h, c, summary)  # the very chunk the summary records, in its place (not a swapped or foreign one)
    if frames is None and any(h.stored["rgb"] == "frames" for h in handles):
        warnings.warn(f"the chunk colours of {run_dir} are read from its frames at {summary.get('frames')}, which "
                      "cannot be opened: the chunks load without colours", UserWarning, stacklevel=2)
    sims = [(s["s"], np.asarray(s["R"]), np.asarray(s["t"])) for s in summary["stitch"]["sims"]]
    check_unchanged(run_dir, summary)  # the chunks opened are those of the summary read: no writer finished between
    return (handles if lazy else [h.load() for h in handles]), sims, summary
