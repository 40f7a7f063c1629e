"""Small random-weight builds of the real upstream reconstructors, offline on CPU, for tests and ``verify``.

Each family is the upstream code itself — nothing is copied or re-implemented here — built small
(few blocks, narrow heads, random weights, no download) so a forward on 2–4 frames of 56×56 takes
well under a few seconds on a CPU. ``build`` returns the model together with how to feed it:
``run(model, images)``, the image layout it expects and the names of its outputs.

Example::

    >>> from maskattn.models.upstream import availability, build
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
- ``dust3r``, ``mast3r``, ``monst3r``: github.com/naver/dust3r, naver/mast3r, Junyi42/monst3r (with their croco /
  dust3r submodules), through ``MASKATTN_DUST3R_PATH``, ``MASKATTN_MAST3R_PATH``, ``MASKATTN_MONST3R_PATH``
  (``maskattn.models.croco``; ``availability(POINTMAP_FAMILIES)``); ``reconstruct --model`` through
  ``maskattn.models.croco_recon`` (all pairs, upstream's global aligner).
- ``fast3r``: github.com/facebookresearch/fast3r through ``MASKATTN_FAST3R_PATH`` (``maskattn.models.fast3r``; it also
  needs ``lightning-utilities``); ``reconstruct --model`` through ``maskattn.models.fast3r_recon``.
- ``streamvggt``: github.com/wzzheng/StreamVGGT through ``MASKATTN_STREAMVGGT_PATH`` (the clone, holding
  ``src/streamvggt/``; ``maskattn.models.streamvggt``): ``run`` is its streaming ``inference`` loop;
  ``reconstruct --model`` through ``maskattn.models.streamvggt_recon``.
- ``spann3r``: github.com/HengyiWang/spann3r through ``MASKATTN_SPANN3R_PATH`` (the clone, holding ``spann3r/`` and
  its vendored ``dust3r/``, ``croco/``; ``maskattn.models.spann3r``): ``run`` is its ``forward`` over the stream,
  spatial memory; ``heads=True`` required; ``reconstruct --model`` through ``maskattn.models.spann3r_recon``.
- ``cut3r``: github.com/CUT3R/CUT3R through ``MASKATTN_CUT3R_PATH`` (``maskattn.models.cut3r``; it also needs
  ``transformers``); a stream exact under a block, its image-level mean taken over static tokens (docs/MODELS.md);
  ``reconstruct --model`` through ``maskattn.models.cut3r_recon``.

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

from maskattn.errors import MaskAttnError
from maskattn.models import croco, cut3r, fast3r, spann3r, streamvggt
from maskattn.models.da3 import _build_da3
from maskattn.models.family import Family, _import
from maskattn.models.mapanything import _build_mapanything, _dinov2_checkout
from maskattn.models.pi3 import _build_pi3
from maskattn.models.vggt import _build_vggt

FAMILIES = ("vggt", "pi3", "da3", "mapanything")
# The pointmap families (``build``, ``verify``, ``reconstruct --model`` through ``maskattn.models.pointmaps``): the
# CroCo line, called on a pair of views (``maskattn.models.croco``), Fast3R (``maskattn.models.fast3r``), CUT3R
# (``maskattn.models.cut3r``) and the streaming families, run through their own loops (``maskattn.models.streamvggt``)
# or their own forward over the stream (``maskattn.models.spann3r``).
POINTMAP_FAMILIES = ("dust3r", "mast3r", "monst3r", "fast3r", "cut3r", "streamvggt", "spann3r")
MASKING_ONLY = POINTMAP_FAMILIES  # its name before they reconstructed; deprecated, removed in 0.4
_STREAMING = {"streamvggt": streamvggt}
STREAMING = tuple(_STREAMING)  # run through their own loop: a block over it names its frames (images=)
_PROBES = {"fast3r": fast3r.probe, "cut3r": cut3r.probe, "spann3r": spann3r.probe,
           **{name: module.probe for name, module in _STREAMING.items()}}


_PROBE = {"vggt": ("vggt.models.vggt",), "pi3": ("pi3.models.pi3",),
          "da3": ("depth_anything_3.cfg", "depth_anything_3.model.da3"),
          "mapanything": ("mapanything.models", "hydra", "uniception.models.encoders")}


def availability(families=FAMILIES) -> dict[str, str | None]:
    """Per family: None when it can be built here, else the message saying how to make it importable.

    Example::

        >>> sorted(availability())
        ['da3', 'mapanything', 'pi3', 'vggt']
    """
    out: dict[str, str | None] = {}
    for family in families:
        try:
            if family in POINTMAP_FAMILIES:
                _PROBES.get(family, lambda: croco.probe(family))()
                out[family] = None
                continue
            _import(family, *_PROBE[family])
            if family == "mapanything":
                _dinov2_checkout()
            out[family] = None
        except MaskAttnError as err:
            out[family] = str(err)
        except Exception as err:  # upstream code that fails at import time for another reason
            out[family] = f"{family} failed to import: {type(err).__name__}: {err}"
    return out


_BUILDERS = {"vggt": _build_vggt, "pi3": _build_pi3, "da3": _build_da3, "mapanything": _build_mapanything}


def build(family: str, *, seed: int = 0) -> Family:
    """Build ``family`` ("vggt", "pi3", "da3", "mapanything"; or ``POINTMAP_FAMILIES``'s) small with random weights from ``seed``.

    Raises ``MaskAttnError`` naming the environment variable or pip command when its code is not
    importable. The global RNG state is left as it was.
    """
    if family == "fast3r":
        return fast3r.build_fast3r(seed)
    if family == "spann3r":
        return spann3r.build_spann3r(seed)
    if family in _STREAMING:
        return getattr(_STREAMING[family], f"build_{family}")(seed)
    if family == "cut3r":
        return cut3r.build_cut3r(seed)
    if family in POINTMAP_FAMILIES:
        return croco.build_croco(family, seed)
    if family not in _BUILDERS:
        raise MaskAttnError(f"one of {', '.join(FAMILIES + POINTMAP_FAMILIES)}", got=repr(family))
    return _BUILDERS[family](seed)
