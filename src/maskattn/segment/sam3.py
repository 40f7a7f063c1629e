"""SAM3's video predictor (PyPI ``sam3``) from text prompts: every instance of a concept, tracked.

The requests are SAM3's own (``Sam3VideoPredictor.handle_request`` / ``handle_stream_request``, sam3
0.1.4): per text object ``{"type": "start_session", "resource_path": jpeg_folder}``, ``{"type":
"add_prompt", "session_id", "frame_index", "text"}``, ``{"type": "propagate_in_video", "session_id",
"propagation_direction": "both", "start_frame_index"}`` and ``{"type": "close_session"}``. A text prompt
resets SAM3's session (its ``add_prompt`` "starts over" on a semantic prompt), so each text gets its own
session. Every yielded frame carries ``outputs`` with ``out_obj_ids`` int64 (N,), ``out_probs``
(N,), ``out_boxes_xywh`` (N, 4, normalised) and ``out_binary_masks`` bool (N, H, W) at the video's
resolution (objects with an empty mask are left out), plus ``frame_stats``.

SAM3's ids restart at 0 in every session; ``run_sam3`` gives the instances of all texts persistent
track ids, numbered from ``first_id`` in the order (text, SAM3 id), and returns the table.

What it needs: a CUDA GPU (sam3 0.1.4 builds and runs its video model on CUDA only: position encodings,
frame loading and the tracker call ``.cuda()``), and the CLIP BPE vocabulary
``bpe_simple_vocab_16e6.txt.gz`` (in the SAM3 repository's ``assets/``; the PyPI wheel does not ship
it). With ``random_init=True`` and no vocabulary a byte-level one (no merges) is written: the text
encoder's weights are random then anyway.

Example (needs ``sam3`` and a GPU)::

    predictor = build_sam3(checkpoint="sam3.pt", bpe="bpe_simple_vocab_16e6.txt.gz")
    masks, table = run_sam3(predictor, "frames_jpeg/", spec, num_frames=120, first_id=1)
"""

from __future__ import annotations

import gzip
import tempfile
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["build_sam3", "run_sam3", "byte_level_bpe"]


def _import():
    try:
        from sam3.model.sam3_video_predictor import Sam3VideoPredictor
        from sam3.model_builder import build_sam3_video_model
    except ImportError as err:
        raise MaskAttnError("the sam3 package for --model sam3", got=f"not importable ({err})",
                            fix="pip install 'maskattn[segment]' (see the Makefile: sam3 0.1.4 without its "
                                "dependencies, plus ftfy and iopath)") from err
    return Sam3VideoPredictor, build_sam3_video_model


def byte_level_bpe(path) -> Path:
    """Write a CLIP-format BPE file with no merges (every byte its own token): enough for random weights."""
    path = Path(path)
    with gzip.open(path, "wt", encoding="utf-8") as f:
        f.write("#version: 0.2 (byte level, no merges; maskattn random-init only)\n")
    return path


def build_sam3(checkpoint=None, random_init: bool = False, bpe=None, seed: int = 0):
    """SAM3's ``Sam3VideoPredictor`` (on CUDA) with a local checkpoint or random weights."""
    import torch

    Predictor, build = _import()
    if (checkpoint is None) == (not random_init):
        raise MaskAttnError("--model sam3 with exactly one of --checkpoint FILE (sam3.pt) and --random-init",
                            got="both" if checkpoint else "neither", fix="pass --checkpoint sam3.pt, or --random-init")
    if not torch.cuda.is_available():
        raise MaskAttnError("a CUDA GPU for --model sam3 (sam3 0.1.4 builds and runs its video model on CUDA only)",
                            got="no CUDA device", fix="run it on a GPU machine, or use --model sam2 with points / boxes")
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise MaskAttnError("--checkpoint naming a local sam3.pt", got=repr(str(checkpoint)),
                            fix="download it first (facebook/sam3 on the Hugging Face hub)")
    if bpe is None:
        import sam3

        packaged = Path(sam3.__file__).parent.parent / "assets" / "bpe_simple_vocab_16e6.txt.gz"
        if packaged.is_file():
            bpe = packaged
        elif random_init:
            bpe = byte_level_bpe(Path(tempfile.mkdtemp(prefix="maskattn-sam3-")) / "bpe.txt.gz")
        else:
            raise MaskAttnError("--bpe naming SAM3's text vocabulary bpe_simple_vocab_16e6.txt.gz",
                                got="none (the sam3 wheel does not ship it)",
                                fix="take assets/bpe_simple_vocab_16e6.txt.gz from the SAM3 repository and pass --bpe FILE")
    elif not Path(bpe).is_file():
        raise MaskAttnError("--bpe naming a local bpe_simple_vocab_16e6.txt.gz", got=repr(str(bpe)))
    state = None
    if checkpoint is not None:
        from maskattn.recon.weights import read_weights

        state = read_weights(checkpoint, "SAM3")  # checked here; sam3 itself never reads the file
    torch.manual_seed(seed)
    model = build(checkpoint_path=None, load_from_HF=False, bpe_path=str(bpe), device="cuda").eval()
    if state is not None:
        from maskattn.recon.weights import load_weights

        load_weights(model, state, family="SAM3", configuration="sam3 video", path=checkpoint)

    class _Predictor(Predictor):
        """SAM3's predictor around a model built here (its own __init__ would download the weights)."""

        def __init__(self, model):
            self.model, self.async_loading_frames, self.video_loader_type = model, False, "cv2"

    return _Predictor(model)


def run_sam3(predictor, jpeg_folder, spec, num_frames: int, first_id: int = 1):
    """``({frame: {track id: bool (H, W)}}, [{id, text, sam3_obj_id}])`` for every text object of ``spec``."""
    if spec.prompted:
        raise MaskAttnError("--model sam3 with text objects only ({\"text\": …})",
                            got=f"prompted objects {[o.id for o in spec.prompted]}",
                            fix="use --model sam2 for points / boxes, or give these objects a text")
    per_text = []
    for o in spec.named:
        sid = predictor.handle_request({"type": "start_session", "resource_path": str(jpeg_folder)})["session_id"]
        try:
            predictor.handle_request({"type": "add_prompt", "session_id": sid, "frame_index": o.frame, "text": o.text})
            frames: dict[int, dict[int, np.ndarray]] = {}
            for res in predictor.handle_stream_request({"type": "propagate_in_video", "session_id": sid,
                                                        "propagation_direction": "both", "start_frame_index": o.frame}):
                frames[int(res["frame_index"])] = outputs_to_masks(res["outputs"], f"SAM3 frame {res['frame_index']}")
        finally:
            predictor.handle_request({"type": "close_session", "session_id": sid})
        missing = [t for t in range(num_frames) if t not in frames]
        if missing:
            raise MaskAttnError("SAM3 outputs for every frame", got=f"none for frames {missing[:5]} (text {o.text!r})")
        per_text.append((o, frames))
    masks: dict[int, dict[int, np.ndarray]] = {t: {} for t in range(num_frames)}
    table, next_id = [], first_id
    for o, frames in per_text:
        local = sorted({i for f in frames.values() for i in f})
        ids = {}
        for j in local:
            ids[j] = next_id
            table.append({"id": next_id, "text": o.text, "sam3_obj_id": j})
            next_id += 1
        for t, f in frames.items():
            for j, m in f.items():
                masks[t][ids[j]] = m
    return masks, table


def outputs_to_masks(outputs, where: str) -> dict:
    """One SAM3 ``outputs`` dict → ``{sam3 obj id: bool (H, W)}``, its shapes checked."""
    try:
        ids = np.asarray(outputs["out_obj_ids"]).reshape(-1)
        bm = np.asarray(outputs["out_binary_masks"])
    except KeyError as err:
        raise MaskAttnError("SAM3 outputs with out_obj_ids and out_binary_masks", got=f"{where}: keys {sorted(outputs)}") from err
    if bm.ndim != 3 or bm.shape[0] != ids.shape[0]:
        raise MaskAttnError("out_binary_masks (N, H, W) for N ids", got=f"{where}: ids {ids.shape}, masks {bm.shape}")
    return {int(i): bm[k].astype(bool) for k, i in enumerate(ids)}
