"""maskattn.testing.families: the small builds of the real upstream code are what they claim to be.

Families whose code is not importable here are skipped with the message saying how to make them
importable (an environment variable naming a checkout, or a pip command).
"""

from __future__ import annotations

import sys

import pytest
import torch

from maskattn import MaskAttnError
from maskattn.testing import families
from maskattn.testing.families import FAMILIES, availability, build

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

AVAILABLE = availability()
_BUILT: dict = {}  # seed-0 builds made by the first test, reused by the seed test


def need(family: str):
    return pytest.mark.skipif(AVAILABLE[family] is not None, reason=str(AVAILABLE[family]))


def _first(out):
    return out[0] if isinstance(out, list) else out


@pytest.mark.parametrize("family", FAMILIES)
def test_each_family_runs_small_and_gives_its_named_outputs_at_the_input_resolution(family):
    if AVAILABLE[family] is not None:
        pytest.skip(AVAILABLE[family])
    sys_path = list(sys.path)
    rng = torch.get_rng_state()
    hub = torch.hub.get_dir()
    fam = _BUILT[family] = build(family, seed=0)
    assert torch.equal(torch.get_rng_state(), rng)  # building does not consume the caller's RNG
    assert torch.hub.get_dir() == hub  # MapAnything's private hub folder for dinov2 is undone
    assert sys.path == sys_path  # the checkout is on sys.path only while importing / running
    H, W = 42, 56
    images = fam.example(frames=3, height=H, width=W)
    assert images.shape == (1, 3, 3, H, W) and 0 <= images.min() and images.max() <= 1
    out = _first(fam.run(fam.model, images))
    assert sys.path == sys_path
    present = [k for k in fam.outputs if k in out]
    assert present, f"none of {fam.outputs} in {sorted(out)}"
    per_pixel = [k for k in present if torch.is_tensor(out[k]) and (H, W) in
                 {tuple(out[k].shape[i:i + 2]) for i in range(out[k].dim() - 1)}]
    assert per_pixel, "a reconstructor predicts something per pixel"
    assert all(torch.isfinite(out[k]).all() for k in present if torch.is_tensor(out[k]))


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_same_weights_other_seed_other_weights(family):
    if AVAILABLE[family] is not None:
        pytest.skip(AVAILABLE[family])
    if family == "mapanything":
        pytest.skip("slow to build three times; the seed handling is the same code path as the others")
    first = _BUILT.get(family) or build(family, seed=0)
    a, b, c = (m.model.state_dict() for m in (first, build(family, seed=0), build(family, seed=1)))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


@need("vggt")
def test_vggt_namespace_is_restored_and_the_build_is_small():
    import vggt.heads.track_head as th
    import vggt.models.vggt as vm

    before = {n: getattr(vm, n) for n in ("Aggregator", "CameraHead", "DPTHead", "TrackHead")}
    before_th = th.DPTHead
    fam = build("vggt")
    assert {n: getattr(vm, n) for n in before} == before and th.DPTHead is before_th
    # twin: the upstream defaults are not what we built (24 blocks, width 1024), so the patch did act
    assert len(fam.model.aggregator.frame_blocks) == 4 < 24
    assert fam.model.aggregator.camera_token.shape[-1] == 384 != 1024


@need("vggt")
def test_vggt_namespace_is_restored_when_the_build_fails(monkeypatch):
    import vggt.models.vggt as vm

    before = vm.Aggregator

    def boom(*a, **k):
        raise RuntimeError("upstream constructor failed")

    monkeypatch.setattr(vm, "VGGT", boom)
    with pytest.raises(RuntimeError, match="upstream constructor failed"):
        build("vggt")
    assert vm.Aggregator is before


@need("pi3")
def test_pi3_namespace_is_restored_and_the_build_is_small():
    import pi3.models.pi3 as pm

    before = (pm.dinov2_vitl14_reg, pm.TransformerDecoder)
    fam = build("pi3")
    assert (pm.dinov2_vitl14_reg, pm.TransformerDecoder) == before
    assert len(fam.model.decoder) == 4 and len(fam.model.encoder.blocks) == 2


def test_a_checkout_variable_naming_the_wrong_folder_is_refused_with_the_variable_name(monkeypatch, tmp_path):
    monkeypatch.setenv("MASKATTN_VGGT_PATH", str(tmp_path))
    with pytest.raises(MaskAttnError, match="MASKATTN_VGGT_PATH"):
        build("vggt")
    assert "MASKATTN_VGGT_PATH" in availability()["vggt"]


def test_code_that_does_not_import_is_refused_with_the_fix(monkeypatch, tmp_path):
    (tmp_path / "pi3").mkdir()
    (tmp_path / "pi3" / "__init__.py").write_text("raise ImportError('no module named curope')\n")
    monkeypatch.setenv("MASKATTN_PI3_PATH", str(tmp_path))
    for name in [m for m in sys.modules if m == "pi3" or m.startswith("pi3.")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(MaskAttnError, match="MASKATTN_PI3_PATH") as err:
        build("pi3")
    assert "curope" in str(err.value)


def test_unknown_family_is_refused():
    with pytest.raises(MaskAttnError, match="vggt, pi3, da3, mapanything, dust3r"):
        build("dust4r")


def test_example_refuses_sizes_that_are_not_multiples_of_the_patch():
    fam = families.Family("x", torch.nn.Identity(), lambda m, x: {}, "", (), 14, "")
    with pytest.raises(MaskAttnError, match="multiples of the patch size 14"):
        fam.example(height=50, width=56)


@pytest.mark.parametrize("family", ["da3", "mapanything"])
def test_run_is_the_forward_on_inputs(family):
    fam = _BUILT.get(family)
    if fam is None:
        if AVAILABLE[family] is not None:
            pytest.skip(AVAILABLE[family])
        fam = build(family)
    images = fam.example(frames=2, height=28, width=42, seed=3)
    with torch.no_grad():
        direct = fam.model(fam.inputs(images))
    via_run = fam.run(fam.model, images)
    direct, via_run = (x if isinstance(x, list) else [x] for x in (direct, via_run))
    for d, r in zip(direct, via_run):
        assert all(torch.equal(d[k], r[k]) for k in fam.outputs if k in d)
