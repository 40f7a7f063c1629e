"""The full-size release architectures build through ``maskattn.models.releases`` — the allow-lists' upper bounds,
not the small builds the other tests load — on the ``meta`` device (no memory, no weights): each release's own
args string (taken from the checkout's README or training config at test time, not written here) parses, passes
``check_kwargs``, gets upstream's ``load_model`` rewrites and builds with upstream's classes; Spann3R's 512-dpt
DUSt3R too, and StreamVGGT's ``StreamVGGT()`` on the CPU (its constructor reads a tensor's value). Their size is read against the architecture's own facts (ViT-L
encoder: 24 blocks of width 1024; VGGT's aggregator: ViT-L/14 at 518, 24 frame and 24 global blocks). Twin: the same
string one step past the bound (25 encoder blocks) is refused before anything is built."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from maskattn.errors import MaskAttnError
from maskattn.models import releases
from maskattn.models.upstream import availability

AVAILABLE = availability(("dust3r", "mast3r", "monst3r", "cut3r", "streamvggt", "spann3r"))


def needs(family):
    return pytest.mark.skipif(AVAILABLE[family] is not None, reason=str(AVAILABLE[family]))


def _checkout(family) -> Path:
    if family == "cut3r":
        from maskattn.models.cut3r import checkout
        return Path(checkout())
    from maskattn.models.croco import checkout
    return Path(checkout(family))


def _release_strings(family):
    """The constructor strings the checkout documents for its releases (README; CUT3R: config/*.yaml)."""
    root = _checkout(family)
    if family == "cut3r":
        texts = [p.read_text() for p in sorted((root / "config").glob("*.yaml"))]
        pattern = r"ARCroco3DStereo\(ARCroco3DStereoConfig\([^\n\"]*?\)\)"
    else:
        texts = [(root / "README.md").read_text()]
        pattern = r"(?:AsymmetricCroCo3DStereo|AsymmetricMASt3R)\([^\n\"`]*?\)(?=[\"'`\s]|$)"
    found = sorted({m for t in texts for m in re.findall(pattern, t, re.M)})
    return [s for s in found if "img_size=(512" in s or "img_size=(224" in s]


def _meta_build(family, text):
    _, kwargs = releases.parse_model_string(text, family)
    releases.check_kwargs(family, kwargs, "args.model")
    with torch.device("meta"):
        return releases.build_release(family, releases.load_model_rewrites(kwargs))


@pytest.mark.parametrize("family", [pytest.param(f, marks=needs(f)) for f in ("dust3r", "mast3r", "cut3r")])
def test_every_release_string_the_checkout_documents_builds_at_full_size(family):
    strings = _release_strings(family)
    assert strings, f"no release string found in the {family} checkout"
    for text in strings:
        model = _meta_build(family, text)
        assert {p.device.type for p in model.parameters()} == {"meta"}
        assert len(model.enc_blocks) == 24 and model.enc_blocks[0].norm1.normalized_shape == (1024,)  # ViT-L
        assert sum(p.numel() for p in model.parameters()) > 3e8


@pytest.mark.parametrize("family", [pytest.param(f, marks=needs(f)) for f in ("dust3r", "mast3r", "cut3r")])
def test_twin_one_step_past_the_release_is_refused_before_building(family):
    text = _release_strings(family)[0].replace("enc_depth=24", "enc_depth=25")
    with pytest.raises(MaskAttnError, match="enc_depth"):
        _meta_build(family, text)


def _training_default(path: Path) -> str:
    """The ``--model`` default of an upstream ``training.py`` (the string its releases were trained with)."""
    import ast

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and node.args[0].value == "--model":
            return next(k.value.value for k in node.keywords if k.arg == "default")
    raise AssertionError(f"no --model default in {path}")


@needs("monst3r")
def test_monst3rs_training_string_builds_at_full_size():
    """MonST3R's releases (``MonST3R_PO-TA-S-W_ViTLarge_BaseDecoder_512_dpt``) are trained with its ``training.py``'s
    ``--model`` default, DUSt3R's 512-dpt architecture with ``freeze='encoder'``."""
    text = " ".join(_training_default(_checkout("monst3r") / "dust3r" / "training.py").split())
    assert "img_size=(512, 512)" in text and "head_type='dpt'" in text
    model = _meta_build("monst3r", text)
    assert len(model.enc_blocks) == 24 and len(model.dec_blocks) == 12


@needs("streamvggt")
def test_streamvggt_full_size_builds():
    """On the CPU, for real (its constructor calls ``.item()``, which the meta device refuses): ~5 GB, ~30 s."""
    model = releases.build_release("streamvggt")
    agg = model.aggregator
    assert len(agg.frame_blocks) == len(agg.global_blocks) == 24
    assert agg.patch_embed.patch_embed.proj.out_channels == 1024 and agg.patch_embed.patch_embed.patch_size == (14, 14)
    assert sum(p.numel() for p in model.parameters()) > 9e8  # "1B"


@needs("spann3r")
def test_spann3r_builds_around_dust3rs_512_dpt():
    with torch.device("meta"):
        model = releases.build_release("spann3r")
    assert len(model.dust3r.enc_blocks) == 24 and len(model.dust3r.dec_blocks) == 12
    assert {p.device.type for p in model.parameters()} == {"meta"}


def test_a_family_without_a_release_architecture_is_refused():
    with pytest.raises(MaskAttnError, match="release architecture"):
        releases.build_release("fast3r")
