"""StreamVGGT (github.com/wzzheng/StreamVGGT): VGGT made causal, run one frame at a time through its own
``inference(frames)`` loop with a KV cache, built small with random weights from its own code
(``upstream.build("streamvggt")``), through ``MASKATTN_STREAMVGGT_PATH`` (the clone: the folder holding
``src/streamvggt/``, or that ``src`` folder itself).

``StreamVGGT.inference(frames)`` takes a list of S view dicts (``img`` (1, 3, H, W) in [0, 1]) and, for frame i,
runs its aggregator on that frame alone (``use_cache=True``): each global block concatenates the cached keys and
values of frames 0 … i−1 (``past_key_values``, before its q/k norm and RoPE) with frame i's own, the camera head's
trunk does the same with its camera tokens (``past_key_values_camera``), and the DPT heads read frame i's tokens.
It returns a ``StreamVGGTOutput`` whose ``ress`` holds one dict per frame (``pts3d_in_other_view``, ``conf``,
``depth``, ``depth_conf``, ``camera_pose``). Its loop takes one batch row only: ``frame["img"].unsqueeze(0)`` makes
the frame's batch axis the aggregator's sequence axis, and with B > 1 the cached camera token (one) no longer
matches the patch tokens (B) — so B = 1. ``model(views)`` (all frames at once, a causal mask over frames) is its
training forward.

``Family.inputs`` builds the view list from images (1, S, 3, H, W) in [0, 1]; ``run`` calls ``inference`` and
returns the per-frame dicts. One ``mask_dynamic`` block spans the whole loop: pass ``images=`` (the frames the
masks describe), since the model's forward is not what is called.

Importing: the clone holds two packages, ``streamvggt`` and an older copy of ``vggt``; only ``streamvggt`` is
imported, under that name cleared from ``sys.modules`` and put back afterwards (``croco._own_modules``), so a VGGT
checkout in the same process is untouched. It imports ``huggingface_hub`` (``PyTorchModelHubMixin``) and
``transformers`` (``ModelOutput``) at module level; both are installed with maskattn's test extras.

Shrinking: as for VGGT, by the same ``maskattn.models.vggt.small_vggt`` on ``streamvggt.models.streamvggt``: 4
aggregator blocks, a ViT-S/14-reg patch embedding cut to 2 blocks, one camera-trunk block, DPT widths 32.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import warnings

import torch

from maskattn.errors import MaskAttnError
from maskattn.models.croco import _own_modules
from maskattn.models.family import Family
from maskattn.models.vggt import small_vggt

ENV = "MASKATTN_STREAMVGGT_PATH"
GITHUB = "https://github.com/wzzheng/StreamVGGT"
OUTPUTS = ("pts3d_in_other_view", "conf", "depth", "depth_conf", "camera_pose")


def checkout() -> str:
    """The folder to put on ``sys.path`` (the clone's ``src``), checked to hold the model code; raises otherwise."""
    path = os.environ.get(ENV)
    if not path:
        raise MaskAttnError(f"{ENV} naming a checkout of StreamVGGT", got="unset", fix=f"set {ENV} to a clone of {GITHUB}")
    for root in (os.path.join(path, "src"), path):
        if os.path.isfile(os.path.join(root, "streamvggt", "models", "streamvggt.py")):
            return root
    raise MaskAttnError(f"{ENV} naming a checkout that holds src/streamvggt/models/streamvggt.py", got=repr(path),
                        fix=f"point {ENV} at a clone of {GITHUB}")


def _import(root: str):
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            return (importlib.import_module("streamvggt.models.streamvggt"),
                    importlib.import_module("streamvggt.heads.track_head"))
    except ImportError as err:
        raise MaskAttnError("the StreamVGGT model code importable", got=f"{type(err).__name__}: {err}",
                            fix=f"set {ENV} to a clone of {GITHUB}; pip install huggingface_hub transformers einops") from err


def probe() -> None:
    root = checkout()
    with _own_modules(root, extra=("streamvggt",)):
        _import(root)


def _views(images: torch.Tensor):
    """(1, S, 3, H, W) in [0, 1] → StreamVGGT's list of S frame dicts (``img`` (1, 3, H, W); its aggregator
    normalises)."""
    if images.ndim != 5 or images.shape[0] != 1:
        raise MaskAttnError("images (1, S, 3, H, W): StreamVGGT's inference loop takes one batch row",
                            got=f"shape {tuple(images.shape)}", fix="run one stream per call")
    return [dict(img=images[:, s]) for s in range(images.shape[1])]


def build_streamvggt(seed: int = 0) -> Family:
    root = checkout()
    with _own_modules(root, extra=("streamvggt",)):
        vm, th = _import(root)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = small_vggt(vm, th, "StreamVGGT", seed)
    model.eval()

    def run(model, images):
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.cuda.amp.autocast(enabled=False) in its loop
            return list(model.inference(_views(images)).ress)

    return Family("streamvggt", model, run, "(1, S, 3, H, W) in [0, 1]: one stream, its frames in order", OUTPUTS,
                  14, root, seed, notes=("run = model.inference(frames): one frame per step, KV cache",),
                  inputs=_views)
