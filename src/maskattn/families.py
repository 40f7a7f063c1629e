"""Small random-weight builds of the real upstream reconstructors, offline on CPU, for tests and ``verify``.

Each family is the upstream code itself — nothing is copied or re-implemented here — built small
(few blocks, narrow heads, random weights, no download) so a forward on 2–4 frames of 56×56 takes
well under a few seconds on a CPU. ``build`` returns the model together with how to feed it:
``run(model, images)``, the image layout it expects and the names of its outputs.

Example::

    >>> from maskattn.families import availability, build
    >>> if availability()["da3"] is None:            # None = importable; else the fix, for a pytest skip
    ...     fam = build("da3", seed=0)
    ...     images = fam.example(frames=2, height=56, width=56)
    ...     out = fam.run(fam.model, images)
    ...     print(fam.layout, sorted(k for k in fam.outputs if k in out))
    ... else:
    ...     print("(B, S, 3, H, W) in [0, 1]", ['depth', 'depth_conf', 'extrinsics', 'intrinsics'])
    (B, S, 3, H, W) in [0, 1] ['depth', 'depth_conf', 'extrinsics', 'intrinsics']

Where the code comes from (code only on GitHub is found through an environment variable naming a
checkout, i.e. the folder that holds the package directory):

- ``vggt``: github.com/facebookresearch/vggt, found through ``MASKATTN_VGGT_PATH`` (the folder holding ``vggt/``).
- ``pi3``: github.com/yyfz/Pi3, through ``MASKATTN_PI3_PATH`` (the folder holding ``pi3/``).
- ``da3``: PyPI, ``pip install --no-deps depth-anything-3==0.1.1 addict omegaconf``.
- ``mapanything``: github.com/facebookresearch/map-anything, through ``MASKATTN_MAPANYTHING_PATH`` (the folder
  holding ``mapanything/`` and ``configs/``) and ``MASKATTN_DINOV2_PATH`` (a github.com/facebookresearch/dinov2
  checkout, for ``torch.hub``); it also needs ``hydra-core`` and ``uniception``.

When a variable is unset, an already importable package is used. The checkout is put on
``sys.path`` only while the family is imported and while ``run`` runs (upstream code may import
lazily), then removed again, so a checkout's other top-level folders (``configs``, ``scripts``)
never shadow anything afterwards; the imported modules stay in ``sys.modules``.

Shrinking goes through the constructors' own arguments where they exist; where a constructor fixes
a size (VGGT's heads, π³'s encoder and decoders) the name it looks up in its module is replaced for
the duration of the build and put back in ``finally``; block lists are cut after construction.
MapAnything's DINOv2 encoder always calls ``torch.hub.load("facebookresearch/dinov2", ...)``: the
build points ``torch.hub`` at a private temporary hub folder holding a link to the dinov2 checkout
(``hub/facebookresearch_dinov2_main``) and restores the previous hub folder afterwards, so nothing
is downloaded and the user's ``$TORCH_HOME`` is not touched.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable

import torch

from maskattn.errors import MaskAttnError

FAMILIES = ("vggt", "pi3", "da3", "mapanything")

_ENV = {"vggt": "MASKATTN_VGGT_PATH", "pi3": "MASKATTN_PI3_PATH", "mapanything": "MASKATTN_MAPANYTHING_PATH"}
_PACKAGE = {"vggt": "vggt", "pi3": "pi3", "da3": "depth_anything_3", "mapanything": "mapanything"}
_GITHUB = {"vggt": "https://github.com/facebookresearch/vggt", "pi3": "https://github.com/yyfz/Pi3",
           "mapanything": "https://github.com/facebookresearch/map-anything"}
_DINOV2_ENV = "MASKATTN_DINOV2_PATH"
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Family:
    """A built family: the model and how to feed it.

    ``run(model, images)`` takes images in ``layout`` (values in [0, 1]) and returns the model's own
    outputs (a dict; for MapAnything a list of per-view dicts) under ``torch.no_grad``; it equals
    ``model(inputs(images))``, where ``inputs`` turns the images into what the forward takes (the
    family's normalisation; MapAnything's list of view dicts, also what ``model.infer`` takes).
    ``outputs`` names the entries of that dict. ``example(frames, height, width)`` makes a random
    image tensor of that layout.
    """

    name: str
    model: torch.nn.Module
    run: Callable[[torch.nn.Module, torch.Tensor], Any]
    layout: str
    outputs: tuple[str, ...]
    patch_size: int
    source: str
    seed: int = 0
    notes: tuple[str, ...] = field(default=())
    inputs: Callable[[torch.Tensor], Any] = lambda images: images

    def example(self, frames: int = 2, height: int = 56, width: int = 56, *, batch: int = 1,
                seed: int | None = None) -> torch.Tensor:
        """Random images (batch, frames, 3, height, width) in [0, 1]; height, width multiples of the patch size."""
        if height % self.patch_size or width % self.patch_size:
            raise MaskAttnError(f"height and width multiples of the patch size {self.patch_size}",
                                got=f"{height}x{width}", fix=f"use e.g. {4 * self.patch_size}x{4 * self.patch_size}")
        g = torch.Generator().manual_seed(self.seed if seed is None else seed)
        return torch.rand(batch, frames, 3, height, width, generator=g)


# ------------------------------------------------------------------ finding the code
def _checkout(family: str) -> str | None:
    env = _ENV.get(family)
    path = os.environ.get(env) if env else None
    if path and not os.path.isdir(os.path.join(path, _PACKAGE[family])):
        raise MaskAttnError(f"{env} naming a checkout that holds the folder {_PACKAGE[family]}/",
                            got=repr(path), fix=f"point {env} at a clone of {_GITHUB[family]}")
    return path or None


@contextlib.contextmanager
def _on_path(path: str | None):
    """``path`` first on ``sys.path`` inside the block only (nothing when ``path`` is None)."""
    if path is None or path in sys.path:
        yield
        return
    sys.path.insert(0, path)
    try:
        yield
    finally:
        with contextlib.suppress(ValueError):
            sys.path.remove(path)


def _not_importable(family: str, err: BaseException) -> MaskAttnError:
    if family == "da3":
        fix = "pip install --no-deps depth-anything-3==0.1.1 addict omegaconf"
    else:
        fix = (f"set {_ENV[family]} to a clone of {_GITHUB[family]} (the folder holding {_PACKAGE[family]}/)"
               + (", pip install hydra-core uniception, and set MASKATTN_DINOV2_PATH to a clone of "
                  "https://github.com/facebookresearch/dinov2" if family == "mapanything" else ""))
    return MaskAttnError(f"the {family} code importable", got=f"{type(err).__name__}: {err}", fix=fix)


def _import(family: str, *modules: str):
    path = _checkout(family)
    try:
        with _on_path(path):
            return path, [importlib.import_module(m) for m in modules]
    except ImportError as err:
        raise _not_importable(family, err) from err


_PROBE = {"vggt": ("vggt.models.vggt",), "pi3": ("pi3.models.pi3",),
          "da3": ("depth_anything_3.cfg", "depth_anything_3.model.da3"),
          "mapanything": ("mapanything.models", "hydra", "uniception.models.encoders")}


def availability() -> dict[str, str | None]:
    """Per family: None when it can be built here, else the message saying how to make it importable.

    Example::

        >>> sorted(availability())
        ['da3', 'mapanything', 'pi3', 'vggt']
    """
    out: dict[str, str | None] = {}
    for family in FAMILIES:
        try:
            _import(family, *_PROBE[family])
            if family == "mapanything":
                _dinov2_checkout()
            out[family] = None
        except MaskAttnError as err:
            out[family] = str(err)
        except Exception as err:  # upstream code that fails at import time for another reason
            out[family] = f"{family} failed to import: {type(err).__name__}: {err}"
    return out


@contextlib.contextmanager
def _patched(module, **replacements):
    """Replace names in an upstream module for the duration of the block; always put them back."""
    saved = {name: getattr(module, name) for name in replacements}
    try:
        for name, value in replacements.items():
            setattr(module, name, value)
        yield saved
    finally:
        for name, value in saved.items():
            setattr(module, name, value)


# ------------------------------------------------------------------ VGGT
def _build_vggt(seed: int) -> Family:
    path, (vm, th) = _import("vggt", "vggt.models.vggt", "vggt.heads.track_head")
    depth = 4
    idx = list(range(depth))
    small_dpt = dict(features=32, out_channels=[32, 64, 128, 128], intermediate_layer_idx=idx)
    with torch.random.fork_rng(), _patched(vm, Aggregator=vm.Aggregator, CameraHead=vm.CameraHead,
                                           DPTHead=vm.DPTHead, TrackHead=vm.TrackHead) as orig, \
            _patched(th, DPTHead=th.DPTHead) as orig_th:
        torch.manual_seed(seed)
        vm.Aggregator = partial(orig["Aggregator"], depth=depth, num_heads=6, patch_embed="dinov2_vits14_reg")
        vm.CameraHead = partial(orig["CameraHead"], trunk_depth=1, num_heads=8)
        vm.DPTHead = partial(orig["DPTHead"], **small_dpt)
        th.DPTHead = partial(orig_th["DPTHead"], out_channels=[32, 64, 128, 128], intermediate_layer_idx=idx)
        vm.TrackHead = partial(orig["TrackHead"], features=32, iters=1, hidden_size=64, corr_levels=2, corr_radius=1)
        model = vm.VGGT(embed_dim=384)  # ViT-S/14-reg patch embed: width 384, heads read 2*384
        embed = model.aggregator.patch_embed
        embed.blocks = embed.blocks[:2]
        embed.n_blocks = len(embed.blocks)
    model.eval()

    def run(model, images, query_points=None):
        with torch.no_grad(), _on_path(path):
            return model(images, query_points=query_points)

    return Family("vggt", model, run, "(B, S, 3, H, W) or (S, 3, H, W) in [0, 1]",
                  ("pose_enc", "pose_enc_list", "depth", "depth_conf", "world_points", "world_points_conf", "images",
                   "track", "vis", "conf"), 14, path or "vggt (installed)", seed,
                  ("track, vis, conf only when query_points (B, N, 2) pixel coordinates are passed to run",))


# ------------------------------------------------------------------ π³
def _build_pi3(seed: int) -> Family:
    path, (pm, bb) = _import("pi3", "pi3.models.pi3", "pi3.models.dinov2.hub.backbones")

    def small_decoder(*args, **kw):
        return orig["TransformerDecoder"](*args, **{**kw, "dec_embed_dim": 64, "dec_num_heads": 4, "depth": 1})

    with torch.random.fork_rng(), _patched(pm, dinov2_vitl14_reg=pm.dinov2_vitl14_reg,
                                           TransformerDecoder=pm.TransformerDecoder) as orig:
        torch.manual_seed(seed)
        pm.dinov2_vitl14_reg = bb.dinov2_vits14_reg  # width 384 = the 'small' decoder's width
        pm.TransformerDecoder = small_decoder
        model = pm.Pi3(pos_type="rope100", decoder_size="small")
        model.encoder.blocks = model.encoder.blocks[:2]
        model.encoder.n_blocks = len(model.encoder.blocks)
        model.decoder = model.decoder[:4]  # alternates frame (even index) / global (odd index)
    model.eval()

    def run(model, images):
        with torch.no_grad(), _on_path(path):
            return model(images)

    return Family("pi3", model, run, "(B, N, 3, H, W) in [0, 1]", ("points", "local_points", "conf", "camera_poses"),
                  14, path or "pi3 (installed)", seed)


# ------------------------------------------------------------------ Depth Anything 3
def _build_da3(seed: int) -> Family:
    _, (cfg_mod, _, log) = _import("da3", "depth_anything_3.cfg", "depth_anything_3.model.da3",
                                   "depth_anything_3.utils.logger")
    from importlib.resources import files

    quiet = partial(_patched, log.logger, level=log.LOG_LEVELS["WARN"])  # its INFO lines go to stdout
    cfg = cfg_mod.load_config(str(files("depth_anything_3") / "configs" / "da3-small.yaml"))
    with torch.random.fork_rng(), quiet():
        torch.manual_seed(seed)
        model = cfg_mod.create_object(cfg)  # the smallest released config, as is: ViT-S, 12 blocks
    model.eval()
    mean = torch.tensor(_IMAGENET_MEAN).view(1, 1, 3, 1, 1)
    std = torch.tensor(_IMAGENET_STD).view(1, 1, 3, 1, 1)

    def run(model, images, **kw):
        # DA3's own input processor normalises with ImageNet mean/std before the network.
        with torch.no_grad(), quiet():
            return model((images - mean) / std, **kw)

    import depth_anything_3

    return Family("da3", model, run, "(B, S, 3, H, W) in [0, 1]", ("depth", "depth_conf", "extrinsics", "intrinsics"),
                  14, f"depth-anything-3 {getattr(depth_anything_3, '__version__', '0.1.1')} (PyPI)", seed,
                  ("with S >= 3 views the backbone reorders views (reference view first) before its global "
                   "blocks and restores the order of the returned features",), lambda images: (images - mean) / std)


# ------------------------------------------------------------------ MapAnything
def _dinov2_checkout() -> str:
    path = os.environ.get(_DINOV2_ENV)
    if path:
        if not os.path.isfile(os.path.join(path, "hubconf.py")):
            raise MaskAttnError(f"{_DINOV2_ENV} naming a facebookresearch/dinov2 checkout (with hubconf.py)",
                                got=repr(path), fix="clone https://github.com/facebookresearch/dinov2 and point to it")
        return path
    cached = os.path.join(torch.hub.get_dir(), "facebookresearch_dinov2_main")
    if os.path.isfile(os.path.join(cached, "hubconf.py")):
        return cached
    raise MaskAttnError("the facebookresearch/dinov2 hub code available offline",
                        got=f"{_DINOV2_ENV} unset and no {cached}",
                        fix=f"set {_DINOV2_ENV} to a clone of https://github.com/facebookresearch/dinov2")


_HUB_DIRS: list[str] = []


@contextlib.contextmanager
def _private_hub(dinov2: str):
    """torch.hub pointed at a temporary folder whose facebookresearch_dinov2_main links to ``dinov2``."""
    hub = tempfile.mkdtemp(prefix="maskattn-hub-")
    if not _HUB_DIRS:
        atexit.register(lambda: [shutil.rmtree(d, ignore_errors=True) for d in _HUB_DIRS])
    _HUB_DIRS.append(hub)
    os.symlink(os.path.abspath(dinov2), os.path.join(hub, "facebookresearch_dinov2_main"))
    saved = torch.hub._hub_dir  # None unless someone called set_dir; get_dir() then reads $TORCH_HOME
    torch.hub.set_dir(hub)
    # A `dinov2` imported from elsewhere (the PyPI package has no `dinov2.hub`) would shadow the checkout's
    # while hubconf imports it: set such modules aside for the build and put them back afterwards.
    root = os.path.realpath(dinov2)
    foreign = {name: mod for name, mod in sys.modules.items()
               if (name == "dinov2" or name.startswith("dinov2."))
               and not os.path.realpath(getattr(mod, "__file__", None) or root).startswith(root)}
    for name in foreign:
        del sys.modules[name]
    try:
        yield
    finally:
        torch.hub._hub_dir = saved
        for name in [n for n in sys.modules if n == "dinov2" or n.startswith("dinov2.")]:
            if name in foreign or not foreign:
                continue
            del sys.modules[name]  # the checkout's copies go; the model keeps its own references
        sys.modules.update(foreign)


_MAPANYTHING_OVERRIDES = (
    "machine=default", "model=mapanything", "model/task=images_only", "model.encoder.uses_torch_hub=false",
    "model.encoder.size=small", "model.encoder.name=dinov2_small_4_layers", "model.encoder.keep_first_n_layers=4",
    "+model.encoder.torch_hub_pretrained=false", "model.info_sharing.module_args.depth=4",
    "model.info_sharing.module_args.indices=[1,2]", "model.info_sharing.module_args.dim=192",
    "model.info_sharing.module_args.num_heads=4", "model.pred_head.feature_head.feature_dim=64",
)


def _build_mapanything(seed: int) -> Family:
    path, (mm, hydra, _) = _import("mapanything", "mapanything.models", "hydra", "uniception.models.encoders")
    if path is None or not os.path.isfile(os.path.join(path, "configs", "train.yaml")):
        raise MaskAttnError(f"{_ENV['mapanything']} naming a map-anything checkout with configs/train.yaml",
                            got=repr(path), fix=f"point {_ENV['mapanything']} at a clone of {_GITHUB['mapanything']}")
    dinov2 = _dinov2_checkout()
    with _on_path(path), _private_hub(dinov2), torch.random.fork_rng(), \
            contextlib.redirect_stdout(open(os.devnull, "w")):  # noqa: SIM115 (init_model prints its whole config)
        try:
            cfg = mm._init_hydra_config("configs/train.yaml", list(_MAPANYTHING_OVERRIDES))
            torch.manual_seed(seed)
            model = mm.init_model(cfg.model.model_str, cfg.model.model_config)
        finally:
            hydra.core.global_hydra.GlobalHydra.instance().clear()
    model.eval()
    mean = torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1)  # UniCeption's "dinov2" normalisation = ImageNet
    std = torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1)

    def views(images):
        return [{"img": (images[:, v] - mean) / std, "data_norm_type": ["dinov2"]} for v in range(images.shape[1])]

    def run(model, images):
        """model(views): the raw forward, float32; ``model.infer(views)`` adds amp and post-processing."""
        with torch.no_grad(), _on_path(path):
            return model(views(images))

    return Family("mapanything", model, run, "(B, V, 3, H, W) in [0, 1] -> list of V view dicts",
                  ("pts3d", "pts3d_cam", "ray_directions", "depth_along_ray", "cam_trans", "cam_quats",
                   "metric_scaling_factor", "conf", "non_ambiguous_mask", "non_ambiguous_mask_logits"),
                  14, path, seed, ("run returns a list with one dict per view",), views)


_BUILDERS = {"vggt": _build_vggt, "pi3": _build_pi3, "da3": _build_da3, "mapanything": _build_mapanything}


def build(family: str, *, seed: int = 0) -> Family:
    """Build ``family`` ("vggt", "pi3", "da3" or "mapanything") small with random weights from ``seed``.

    Raises ``MaskAttnError`` naming the environment variable or pip command when its code is not
    importable. The global RNG state is left as it was.
    """
    if family not in _BUILDERS:
        raise MaskAttnError(f"one of {', '.join(FAMILIES)}", got=repr(family))
    return _BUILDERS[family](seed)
