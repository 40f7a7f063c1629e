"""The learned reconstructor (``maskattn.models``) is masked exactly through the generic path (with its twins).

``heads=True``: every output (poses, focal, depth at static pixels) is bit-identical whatever the
dynamic pixels hold. Twins: with ``heads=False`` the depth head's convolutions and the camera head's
pooling carry the dynamic pixels into static depth and into the poses; unmasked, they move everything.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

from maskattn import mask_dynamic, verify
from maskattn.errors import MaskAttnError
from maskattn.masking.adapters import generic, learned, plan_for
from maskattn.masking.layout import TokenLayout
from maskattn.models import LearnedConfig, LearnedReconstructor

pytestmark = pytest.mark.exactness  # rerun by `make test` on one thread with channels-last inputs

from tests.conftest import as_test_layout  # noqa: E402


def _inputs(S=4, H=64, W=80, seed=0):
    gen = torch.Generator().manual_seed(seed)
    images = as_test_layout(torch.rand(1, S, 3, H, W, generator=gen))
    masks = torch.zeros(1, S, H, W, dtype=torch.bool)
    masks[0, 1, 10:30, 20:44] = True   # a hand-sized blob in the middle of frame 1
    masks[0, S - 1, 40:64, 0:30] = True  # one at the corner of the last frame
    return images, masks


def test_heads_true_is_exact_on_every_output():
    images, masks = _inputs()
    report = verify(LearnedReconstructor(), images, masks, heads=True, seeds=1)
    assert report.exact, str(report)
    assert all(o.moves_unmasked for o in report.outputs if o.name in ("depth", "cam2world", "focal")), str(report)


def test_twin_heads_false_lets_dynamic_pixels_move_static_depth_and_poses():
    images, masks = _inputs()
    report = verify(LearnedReconstructor(), images, masks, heads=False, seeds=1)
    assert report.attention_exact and report.tokens_exact, str(report)  # the attention masking itself holds
    assert {"depth", "cam2world", "focal"} <= set(report.not_exact()), str(report)


def test_twin_unmasked_moves_static_depth():
    images, masks = _inputs()
    model = LearnedReconstructor()
    noisy = images.clone()
    noisy[masks[:, :, None].expand_as(noisy)] = torch.rand(int(masks.sum()) * 3)
    with torch.no_grad():
        a, b = model(images), model(noisy)
    static = ~masks
    assert not torch.equal(a["depth"][static], b["depth"][static])
    assert not torch.equal(a["cam2world"][:, 1:], b["cam2world"][:, 1:])


def test_adapter_declares_roles_and_layouts_and_follows_no_op():
    model = LearnedReconstructor()
    plan = plan_for(model)
    assert plan.adapter == "learned" and set(plan.heads) == {"camera_head", "depth_head"}
    assert [s.name for s in plan.sites] == [s.name for s in generic.sites_of(model)]
    assert [s.role for s in plan.sites] == ["frame"] * model.config.depth + ["global"] * model.config.depth
    assert all(s.layout is not None for s in plan.sites)
    images, masks = _inputs(S=3)
    with torch.no_grad(), mask_dynamic(model, masks) as session:
        model(images)
    assert not session._tracks  # nothing to establish on the call: no op of the forward is followed


class _Unannounced(LearnedReconstructor):
    """The same network without its adapter declaration: masked through the generic path (layouts followed)."""

    maskattn_adapter = None


def _masked(model, images, masks, **kw):
    with torch.no_grad(), mask_dynamic(model, masks, **kw) as session:
        out = model(images)
    return out, {name: s.masked for name, s in session.stats.items()}  # outputs, keys masked per site


@pytest.mark.parametrize("config", [LearnedConfig(), LearnedConfig(n_register=2, depth=2, head_layers=(1,))])
def test_declared_layouts_are_those_the_generic_path_establishes(config):
    # The adapter's claim checked against the model's own ops: the generic path follows the patch tokens from
    # the patch embedding to every attention call; the same keys masked give bit-identical outputs.
    declared, followed = LearnedReconstructor(config), _Unannounced(config)
    assert plan_for(followed).adapter == "generic"
    images, masks = _inputs(S=3)
    a, keys_a = _masked(declared, images, masks)
    b, keys_b = _masked(followed, images, masks)
    assert keys_a == keys_b and all(torch.equal(a[k], b[k]) for k in a)


def test_twin_a_wrong_layout_masks_other_keys():
    model = _Unannounced()
    images, masks = _inputs(S=3)
    a, keys_a = _masked(model, images, masks, layout=TokenLayout(suffix=5))  # its 5 special tokens after the patches, not before
    b, keys_b = _masked(model, images, masks)
    assert keys_a == keys_b  # as many keys masked, at other positions: only the outputs tell
    assert not torch.equal(a["depth"], b["depth"]) and not torch.equal(a["cam2world"], b["cam2world"])


def test_the_generic_path_with_named_heads_is_exact_too():
    # Nothing model-specific is needed for exactness: the generic path establishes every layout on the call.
    images, masks = _inputs(S=3)
    assert verify(_Unannounced(), images, masks, heads=["camera_head", "depth_head"], seeds=1).exact


def test_adapter_does_not_import_the_model():
    tree = ast.parse(Path(learned.__file__).read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any(n.startswith("maskattn.models") for n in names)


def test_mask_dynamic_counts_masked_keys():
    images, masks = _inputs()
    model = LearnedReconstructor()
    with torch.no_grad(), mask_dynamic(model, masks, heads=True) as session:
        model(images)
    assert sorted(session.stats_heads) == ["camera_head", "depth_head"]


def test_config_round_trip_and_bad_sizes():
    cfg = LearnedConfig(dim=64, depth=2, head_layers=(0, 1))
    assert LearnedConfig.from_dict(cfg.as_dict()) == cfg
    with pytest.raises(MaskAttnError, match="multiples of 8"):
        LearnedReconstructor()(torch.rand(1, 2, 3, 60, 80))
    with pytest.raises(MaskAttnError, match="power of two"):
        LearnedReconstructor(LearnedConfig(patch_size=14))


def test_small_enough_to_ship():
    n = sum(p.numel() for p in LearnedReconstructor().parameters())
    assert n <= 4_000_000  # ≤ 16 MB of float32
