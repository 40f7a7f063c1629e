"""The training command runs and is deterministic from its seed; the world it draws from varies by seed.

Nothing here trains for real: a two-step run of a tiny configuration at a tiny resolution.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from maskattn.errors import MaskAttnError
from maskattn.models.checkpoint import load_learned, save_learned
from maskattn.models.data import HELD_OUT, TRAIN
from maskattn.models.learned import LearnedConfig, LearnedReconstructor
from maskattn.models.train import main, train
from maskattn.testing.worlds import _free, static_clip

TINY = LearnedConfig(dim=32, depth=1, num_heads=2, head_dim=16, head_layers=(0,))


def _train(path, seed):
    return train(path, steps=2, seed=seed, batch_size=1, frames=2, size=(16, 24), pool=0, config=TINY, progress=False)


def test_two_steps_write_weights_plot_and_record(tmp_path):
    record = _train(tmp_path / "w.safetensors", seed=0)
    model, stored = load_learned(tmp_path / "w.safetensors")
    assert model.config == TINY and stored["steps"] == 2 and stored["seed"] == 0
    assert set(stored["final_losses"]) == {"depth", "translation", "rotation", "focal", "scale", "total"}
    assert (tmp_path / "w.loss.png").read_bytes()[:4] == b"\x89PNG"
    history = json.loads((tmp_path / "w.loss.json").read_text())["history"]
    assert len(history["total"]) == 2 and record["steps"] == 2


def test_same_seed_same_weights_other_seed_other_weights(tmp_path):
    _train(tmp_path / "a.safetensors", seed=3)
    _train(tmp_path / "b.safetensors", seed=3)
    _train(tmp_path / "c.safetensors", seed=4)
    a, b, c = (load_file(str(tmp_path / f"{n}.safetensors")) for n in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)  # twin: the seed matters


def test_training_changes_the_weights(tmp_path):
    _train(tmp_path / "w.safetensors", seed=0)
    trained = load_file(str(tmp_path / "w.safetensors"))
    init = LearnedReconstructor(TINY, seed=0).state_dict()
    assert any(not torch.equal(trained[k], init[k]) for k in init)


def test_command_line_refuses_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "w.pt"), "--steps", "1"])
    assert main(["--out", str(tmp_path / "w.safetensors"), "--steps", "0", "--no-progress"]) == 2
    assert "steps ≥ 1" in capsys.readouterr().err
    assert not (tmp_path / "w.safetensors").exists()


def test_load_refuses_a_file_without_the_config(tmp_path):
    from safetensors.torch import save_file

    save_file(LearnedReconstructor(TINY).state_dict(), str(tmp_path / "bare.safetensors"))
    with pytest.raises(MaskAttnError, match="config in its metadata"):
        load_learned(tmp_path / "bare.safetensors")
    with pytest.raises(MaskAttnError, match="no such file"):
        load_learned(tmp_path / "missing.safetensors")
    save_learned(LearnedReconstructor(TINY), tmp_path / "ok.safetensors")
    assert load_learned(tmp_path / "ok.safetensors")[0].config == TINY  # twin: with its config it loads


def test_static_clips_vary_by_seed_and_reproduce():
    a, b = static_clip((TRAIN, 0, 1), 3, (16, 24)), static_clip((TRAIN, 0, 1), 3, (16, 24))
    c = static_clip((HELD_OUT, 0, 1), 3, (16, 24))
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.cam2world, b.cam2world)
    assert not np.array_equal(a.rgb, c.rgb)  # another split: another clip


@pytest.mark.parametrize("motion", ["walk", "rotate", "stand"])
def test_paths_stay_in_free_space_and_have_their_kind(motion):
    from maskattn.testing.worlds import random_scene

    for i in range(4):
        clip = static_clip((7, i), 5, (16, 24), motion=motion)
        centres = clip.cam2world[:, :3, 3]
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        if motion == "walk":
            assert (steps > 0.04).all()
        else:
            assert (steps == 0).all()
        turns = [np.degrees(np.arccos(np.clip((np.trace(clip.cam2world[0, :3, :3].T @ R) - 1) / 2, -1, 1)))
                 for R in clip.cam2world[1:, :3, :3]]
        assert (np.array(turns) == 0).all() if motion == "stand" else max(turns) > 0.5
        assert clip.static.all() and np.isfinite(clip.depth).all()
    scene = random_scene(np.random.default_rng(0))
    lo, hi = scene.boxes[0]
    assert not _free((lo + hi) / 2, scene)  # twin: the free-space check does refuse a point inside furniture


def test_held_out_evaluation_is_logged_and_does_not_change_the_weights(tmp_path):
    kw = dict(steps=2, seed=0, batch_size=1, frames=2, size=(16, 24), pool=0, config=TINY, progress=False)
    record = train(tmp_path / "e.safetensors", eval_every=1, eval_clips=2, **kw)
    train(tmp_path / "n.safetensors", **kw)
    evals = json.loads((tmp_path / "e.loss.json").read_text())["evals"]
    assert [e["step"] for e in evals] == [1, 2] and record["held_out"] == evals[-1]
    assert {"abs_rel", "abs_rel_constant", "rot_deg", "rot_deg_identity"} <= set(evals[0])
    assert evals[0]["ate_pct"] is None  # 2-frame clips have no Sim(3) ATE: None in the file, not NaN
    a, b = (load_file(str(tmp_path / f"{n}.safetensors")) for n in "en")
    assert all(torch.equal(a[k], b[k]) for k in a)  # evaluating reads the model, never trains it
    assert json.loads((tmp_path / "n.loss.json").read_text())["evals"] == []  # twin: no --eval-every, no evaluations


def test_training_runs_on_its_thread_count_and_gives_the_callers_back(tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        record = train(tmp_path / "w.safetensors", steps=1, seed=0, batch_size=1, frames=2, size=(16, 24), pool=0,
                       config=TINY, progress=False, threads=1)
        assert record["threads"] == 1  # it did switch (the twin of the restore below)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_no_rotation_baseline_is_the_error_of_predicting_the_identity():
    from maskattn.models.evaluate import clip_scores

    clip = static_clip((HELD_OUT, 3), 3, (16, 24), motion="rotate")
    depth = torch.from_numpy(np.nan_to_num(clip.depth, nan=1.0))[None]
    focal = torch.full((1, 3), float(clip.intrinsics[0, 0]))
    still = {"depth": depth, "cam2world": torch.eye(4, dtype=torch.float64).repeat(1, 3, 1, 1), "focal": focal}
    s = clip_scores(still, clip)
    assert s["rot_deg_identity"] > 1 and abs(s["rot_deg"] - s["rot_deg_identity"]) < 1e-9
    rel = np.linalg.inv(clip.cam2world[0]) @ clip.cam2world
    true = {"depth": depth, "cam2world": torch.from_numpy(rel)[None], "focal": focal}
    assert clip_scores(true, clip)["rot_deg"] < 1e-3 < s["rot_deg_identity"]  # twin: the truth's error is ~0
