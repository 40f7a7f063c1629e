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


def test_found_by_the_generic_path_with_named_heads():
    model = LearnedReconstructor()
    plan = plan_for(model)
    assert plan.adapter == "learned" and set(plan.heads) == {"camera_head", "depth_head"}
    assert [s.name for s in plan.sites] == [s.name for s in generic.sites_of(model)]
    assert len(plan.sites) == 2 * model.config.depth and all(s.role == "auto" for s in plan.sites)
    # The plain generic adapter with the heads as patterns is exact too: nothing model-specific is needed.
    images, masks = _inputs(S=3)
    assert verify(model, images, masks, heads=["camera_head", "depth_head"], seeds=1).exact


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
