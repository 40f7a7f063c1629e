"""``LearnedConfig(camera_head="compare" | "compare-embed")``: camera heads that compare every frame with frame 0 by attention.

Its shapes; its config through a weights file's metadata (and a refused value); ``mask_dynamic`` covers its
attention call (``camera_head.compare``, keys read from their origins) so that, with dynamic pixels in frame 0
only, frame 1's pose is bit-identical under gating alone — twin: with that one call skipped, it moves.
"""

from __future__ import annotations

import pytest
import torch

from maskattn import mask_dynamic, verify
from maskattn.errors import MaskAttnError
from maskattn.masking.adapters import plan_for
from maskattn.models.checkpoint import load_learned, read_record, save_learned
from maskattn.models.learned import LearnedConfig, LearnedReconstructor

SMALL = LearnedConfig(dim=32, depth=2, num_heads=2, head_dim=16, head_layers=(1,), camera_head="compare")
EMBED = LearnedConfig(**{**SMALL.as_dict(), "head_layers": (1,), "camera_head": "compare-embed"})
GATED = LearnedConfig(**{**SMALL.as_dict(), "head_layers": (1,), "camera_head": "compare-gated"})
GRID = LearnedConfig(**{**SMALL.as_dict(), "head_layers": (1,), "camera_head": "compare-grid"})
both = pytest.mark.parametrize("config", [SMALL, EMBED, GATED, GRID],
                               ids=["compare", "compare-embed", "compare-gated", "compare-grid"])


def _frame0_dynamic(S=3, H=32, W=48, seed=0):
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(1, S, 3, H, W, generator=gen)
    masks = torch.zeros(1, S, H, W, dtype=torch.bool)
    masks[0, 0, 8:24, 8:32] = True  # frame 0 only: the compare call's keys
    noisy = images.clone()
    noisy[masks[:, :, None].expand_as(noisy)] = torch.rand(int(masks.sum()) * 3, generator=gen)
    return images, noisy, masks


@both
def test_shapes_and_parameter_count(config):
    model = LearnedReconstructor(config, seed=0)
    assert config.parameters_count() == sum(p.numel() for p in model.parameters())
    assert config.parameters_count() > LearnedConfig(**{**config.as_dict(), "head_layers": (1,),
                                                        "camera_head": "pooled"}).parameters_count()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 3, 32, 48))
        feats = model.camera_head.compare(torch.rand(2, 3, 24, 32), 4, 6)
    assert tuple(out["cam2world"].shape) == (2, 3, 4, 4) and tuple(out["focal"].shape) == (2, 3)
    assert tuple(feats.shape) == (6, 6 * config.num_heads)  # without gates: the flow's moments
    assert bool((out["cam2world"][:, 0] == torch.eye(4)).all())


@both
def test_config_round_trip_through_the_weights_metadata(tmp_path, config):
    model = LearnedReconstructor(config, seed=1)
    save_learned(model, tmp_path / "w.safetensors", {"steps": 0})
    stored, _ = read_record(tmp_path / "w.safetensors")
    back, _ = load_learned(tmp_path / "w.safetensors")
    assert stored == config and back.config.camera_head == config.camera_head and back.camera_head.compare is not None
    x = torch.rand(1, 2, 3, 32, 48)
    with torch.no_grad():
        assert torch.equal(back(x)["cam2world"], model(x)["cam2world"])
    # a file without the field (learned-v2's) is the pooled head; an unknown head is refused before anything is built
    assert LearnedConfig.from_dict({k: v for k, v in SMALL.as_dict().items() if k != "camera_head"}).camera_head == "pooled"
    with pytest.raises(MaskAttnError, match="camera_head"):
        LearnedConfig.from_dict({**SMALL.as_dict(), "camera_head": "cost-volume"})


@both
def test_masking_covers_the_compare_call(config):
    model = LearnedReconstructor(config, seed=0)
    names = [s.name for s in plan_for(model).sites]
    assert names[-1] == "camera_head.compare" and "camera_head.compare" not in [
        s.name for s in plan_for(LearnedReconstructor(LearnedConfig(**{**SMALL.as_dict(), "camera_head": "pooled"}))).sites]
    images, noisy, masks = _frame0_dynamic()
    poses = []
    for x in (images, noisy):
        with torch.no_grad(), mask_dynamic(model, masks) as session:
            poses.append(model(x)["cam2world"])
    row = next(r for r in session.report() if r["name"] == "camera_head.compare")
    assert row["calls"] == 1 and row["masked_fraction"] > 0
    assert torch.equal(poses[0][:, 1:], poses[1][:, 1:])  # gating alone: frames 1… see no dynamic pixel


@both
def test_twin_skipping_the_compare_call_lets_frame_0s_dynamic_pixels_move_the_poses(config):
    model = LearnedReconstructor(config, seed=0)
    images, noisy, masks = _frame0_dynamic()
    poses = []
    for x in (images, noisy):
        with torch.no_grad(), mask_dynamic(model, masks, skip=["camera_head.compare"]):
            poses.append(model(x)["cam2world"])
    assert not torch.equal(poses[0][:, 1:], poses[1][:, 1:])


@pytest.mark.parametrize("config", [SMALL, EMBED, GATED], ids=["compare", "compare-embed", "compare-gated"])
def test_heads_true_is_exact_with_the_compare_head(config):
    images, _, masks = _frame0_dynamic()
    masks[0, 2, 16:32, 24:48] = True
    report = verify(LearnedReconstructor(config, seed=0), images, masks, heads=True, seeds=1)
    assert report.exact, str(report)


def test_heads_true_refuses_the_grid_head_loudly():
    # compare-grid feeds camera_head the depth head's inverse depth pooled to the token grid (a conv output):
    # maskattn cannot follow where dynamic tokens sit in it, so heads=True refuses rather than guess
    images, _, masks = _frame0_dynamic()
    masks[0, 2, 16:32, 24:48] = True
    with pytest.raises(MaskAttnError, match="camera_head"):
        verify(LearnedReconstructor(GRID, seed=0), images, masks, heads=True, seeds=1)
    # twin: the same call on compare-embed (no depth input) is exact, so the refusal is the grid input's
    assert verify(LearnedReconstructor(EMBED, seed=0), images, masks, heads=True, seeds=1).exact


def _poses(t):  # (B, S, 3) translations, identity rotations → (B, S, 4, 4)
    pose = torch.eye(4).repeat(*t.shape[:2], 1, 1)
    pose[..., :3, 3] = t
    return pose


def test_direction_loss_is_off_by_default_and_scores_the_direction_only():
    from maskattn.models.losses import losses

    depth = torch.full((1, 3, 4, 4), 2.0)
    truth = _poses(torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 0, 0]]]))  # frame 2 does not move: not scored
    out = {"depth": depth.clone(), "depth_conf": torch.ones_like(depth), "focal": torch.ones(1, 3),
           "cam2world": _poses(torch.tensor([[[0.0, 0, 0], [5, 0, 0], [0, 3, 0]]]))}  # right direction, 5× too far
    off = losses(out, depth, truth, torch.ones(1))
    on = losses(out, depth, truth, torch.ones(1), direction=2.0)
    assert "direction" not in off and torch.equal(on["translation"], off["translation"])
    assert float(on["direction"]) < 1e-6 and torch.allclose(on["total"], off["total"])
    # twin: the same magnitude the other way round costs 1 − cos = 2, weighted by 2
    out["cam2world"] = _poses(torch.tensor([[[0.0, 0, 0], [-5, 0, 0], [0, 3, 0]]]))
    off, on = losses(out, depth, truth, torch.ones(1)), losses(out, depth, truth, torch.ones(1), direction=2.0)
    assert abs(float(on["direction"]) - 2.0) < 1e-5 and abs(float(on["total"] - off["total"]) - 4.0) < 1e-4
