"""Fast3R (github.com/facebookresearch/fast3r): all views in one pass, built small with random weights from its own
code (``upstream.build("fast3r")``), through ``MASKATTN_FAST3R_PATH`` (the checkout holding ``fast3r/``).

``Fast3R(views)`` takes a list of S view dicts (``img`` (B, 3, H, W) normalised to [−1, 1], ``true_shape``); its
CroCo encoder runs the view-major ``cat`` of all views, its decoder the ``cat`` of every view's tokens along the
token axis (global attention over all frames), and its DPT heads the view-major ``rearrange`` of each layer.
``Family.inputs`` builds the views from images (B, S, 3, H, W) in [0, 1]; ``run`` returns the per-view result
dicts (``pts3d_in_other_view``, ``conf``, ``pts3d_local``, ``conf_local``).

Importing: ``fast3r/utils/__init__.py`` imports Lightning / Hydra training helpers; the model module needs only
``fast3r.utils.pylogger`` (``lightning-utilities``). The build registers ``fast3r.utils`` as a bare package (its
folder, without running its ``__init__``) while it imports, so nothing of the training stack is needed; the
checkout's modules are kept out of ``sys.modules`` afterwards as for the CroCo line (``croco._own_modules``).

Shrinking: constructor arguments (widths 32, 2 heads, one encoder block); the DPT factory needs a decoder depth
> 9, so it is built with 10 blocks and cut to 3, the DPT hooks pointed at [0, 1, 2, 3], its widths set to 32
through ``PixelwiseTaskWithDPT.__init__`` wrapped for the build only. ``random_image_idx_embedding=False``: with
True (the release's setting) every forward draws new image-index embeddings from the global RNG, so two forwards
of the same images differ and no output can be compared bit for bit — with the release's weights, seed torch's
RNG before each forward to compare.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import sys
import types
import warnings

import torch

from maskattn.errors import MaskAttnError
from maskattn.models.croco import INF, _own_modules
from maskattn.models.family import Family, _patched

ENV = "MASKATTN_FAST3R_PATH"
GITHUB = "https://github.com/facebookresearch/fast3r"
_DIM, _DEC_DEPTH = 32, 3


def checkout() -> str:
    path = os.environ.get(ENV)
    if not path:
        raise MaskAttnError(f"{ENV} naming a checkout of fast3r", got="unset", fix=f"set {ENV} to a clone of {GITHUB}")
    if not os.path.isfile(os.path.join(path, "fast3r", "models", "fast3r.py")):
        raise MaskAttnError(f"{ENV} naming a checkout that holds fast3r/models/fast3r.py", got=repr(path),
                            fix=f"point {ENV} at a clone of {GITHUB}")
    return path


def _import(path: str):
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            importlib.import_module("fast3r")
            utils = types.ModuleType("fast3r.utils")  # its __init__ imports the training stack: the folder only
            utils.__path__ = [os.path.join(path, "fast3r", "utils")]
            sys.modules["fast3r.utils"] = utils
            return importlib.import_module("fast3r.models.fast3r")
    except ImportError as err:
        raise MaskAttnError("the fast3r model code importable", got=f"{type(err).__name__}: {err}",
                            fix=f"set {ENV} to a clone of {GITHUB}; pip install --no-deps roma einops "
                                "lightning-utilities") from err


def probe() -> None:
    path = checkout()
    with _own_modules(path, extra=("fast3r",)):
        _import(path)


def _views(images: torch.Tensor):
    if images.ndim != 5:
        raise MaskAttnError("images (B, S, 3, H, W)", got=f"shape {tuple(images.shape)}")
    B, S, _, H, W = images.shape
    shape = torch.tensor([[H, W]] * B)
    return [dict(img=(images[:, s] - 0.5) / 0.5, true_shape=shape) for s in range(S)]


def build_fast3r(seed: int = 0) -> Family:
    path = checkout()
    with _own_modules(path, extra=("fast3r",)):
        F = _import(path)
        cls = F.PixelwiseTaskWithDPT
        init = cls.__init__
        small = {"feature_dim": 32, "last_dim": 16}
        with torch.random.fork_rng(), _patched(cls, __init__=lambda self, *a, **k: init(self, *a, **{**k, **small})), \
                warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.manual_seed(seed)
            model = F.Fast3R(
                encoder_args=dict(encoder_type="croco", img_size=64, patch_size=16, patch_embed_cls="PatchEmbedDust3R",
                                  embed_dim=_DIM, num_heads=2, depth=1, mlp_ratio=4, pos_embed="RoPE100",
                                  attn_implementation="pytorch_naive"),
                decoder_args=dict(decoder_type="fast3r", random_image_idx_embedding=False, enc_embed_dim=_DIM,
                                  embed_dim=_DIM, num_heads=2, depth=10, attn_implementation="pytorch_naive"),
                head_args=dict(head_type="dpt", output_mode="pts3d", landscape_only=False, depth_mode=("exp", -INF, INF),
                               conf_mode=("exp", 1, INF), patch_size=16, with_local_head=True))
    model.decoder.dec_blocks = model.decoder.dec_blocks[:_DEC_DEPTH]
    for h in (model.downstream_head, model.downstream_head_local):
        h.dpt.hooks = list(range(_DEC_DEPTH + 1))
    model.eval()

    def run(model, images):
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its CPU autocast(float32) warns
            return model(_views(images))

    return Family("fast3r", model, run, "(B, S, 3, H, W) in [0, 1]", ("pts3d_in_other_view", "conf", "pts3d_local",
                  "conf_local"), 16, path, seed, notes=("random_image_idx_embedding=False",), inputs=_views)
