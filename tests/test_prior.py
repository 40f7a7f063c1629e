"""Module A: D_t in every mode, the near-hand filter, evaluation masks, onsets, prompts, and lossless mask I/O."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from maskattn import MaskAttnError
from maskattn.prior import (InstanceMasks, dynamic_prior, evaluation_masks, near_hand_region, onsets_from_spo,
                            to_sam2_calls, to_sam3_requests, validate_prompts)
from maskattn.prior import io

H, W = 6, 8


def _box(y0, y1, x0, x1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


HAND, CUP, BOX = _box(0, 2, 0, 2), _box(4, 6, 6, 8), _box(0, 2, 6, 8)
TINY = {t: {1: HAND, 3: CUP, 4: BOX} for t in range(6)}
WINDOWS = {3: [(1, 2)], 4: [(4, 4)]}


@pytest.mark.parametrize("mode, expect_cup, expect_box", [
    ("cumulative", [0, 1, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1]),
    ("dynamic", [0, 1, 1, 0, 0, 0], [0, 0, 0, 0, 1, 0]),
    ("all", [1] * 6, [1] * 6),
    ("hands", [0] * 6, [0] * 6),
])
def test_modes_on_a_hand_computed_case(mode, expect_cup, expect_box):
    D = dynamic_prior(TINY, hands={1}, onsets=WINDOWS, mode=mode)
    assert D.shape == (6, H, W)
    assert all(D[t][HAND].all() for t in range(6))  # hands always
    assert [int(D[t][CUP].all()) for t in range(6)] == expect_cup
    assert [int(D[t][BOX].all()) for t in range(6)] == expect_box
    assert not D[:, 3, 3].any()  # nothing else


def test_int_onset_means_cumulative_from_it_and_is_refused_for_dynamic():
    D = dynamic_prior(TINY, hands={1}, onsets={3: 3})
    assert [bool(D[t][CUP].all()) for t in range(6)] == [False, False, False, True, True, True]
    with pytest.raises(MaskAttnError, match="windows"):
        dynamic_prior(TINY, hands={1}, onsets={3: 3}, mode="dynamic")


def test_near_hand_filter_by_hand():
    near = _box(2, 3, 0, 2)  # touching the hand
    far = _box(5, 6, 6, 8)
    inst = {0: {1: HAND, 3: near, 4: far}}
    D = dynamic_prior(inst, hands={1}, onsets={3: 0, 4: 0}, near_hand=(1.0, 0.5))
    assert D[0][near].all() and not D[0][far].any()
    assert not near_hand_region(np.zeros((H, W), bool), 5).any()  # no hand, no neighbourhood
    region = near_hand_region(HAND, 1.0)
    assert region[2, 0] and region[2, 1] and not region[3, 0] and not region[2, 2]  # Euclidean, not square


@given(st.integers(0, 2**31 - 1), st.integers(2, 8))
def test_prior_properties(seed, T):
    rng = np.random.default_rng(seed)
    inst = {t: {tid: rng.random((H, W)) < 0.3 for tid in (1, 2, 3, 4, 5)} for t in range(T)}
    windows = {}
    for tid in (3, 4, 5):
        s = int(rng.integers(0, T))
        windows[tid] = [(s, int(rng.integers(s, T)))]
    priors = {m: dynamic_prior(inst, {1, 2}, windows, mode=m) for m in ("hands", "dynamic", "cumulative", "all")}
    hands = np.stack([inst[t][1] | inst[t][2] for t in range(T)])
    for D in priors.values():
        assert not (hands & ~D).any()  # hands ⊆ D_t in every mode
    assert not (priors["dynamic"] & ~priors["cumulative"]).any()
    assert not (priors["cumulative"] & ~priors["all"]).any()
    # cumulative never switches an object off: once its mask is in D, it stays in D at every later frame
    for tid, ((start, _),) in windows.items():
        for t in range(start, T):
            assert not (inst[t][tid] & ~priors["cumulative"][t]).any()
    # the near-hand filter's kept set grows with r and shrinks with tau (pixel-wise inclusion)
    kept = lambda r, tau: dynamic_prior(inst, {1, 2}, windows, near_hand=(r, tau))  # noqa: E731
    subset = lambda a, b: not (a & ~b).any()  # noqa: E731
    assert subset(kept(0, 0.5), kept(2, 0.5)) and subset(kept(2, 0.5), kept(5, 0.5))
    assert subset(kept(2, 0.9), kept(2, 0.5)) and subset(kept(2, 0.5), kept(2, 0.1))
    assert subset(kept(2, 0.5), priors["cumulative"])


def test_evaluation_masks():
    ev = evaluation_masks(TINY, {1}, WINDOWS)
    assert np.array_equal(ev["instantaneous"], dynamic_prior(TINY, {1}, WINDOWS, mode="dynamic"))
    assert all(ev["footprint"][t][CUP | BOX | HAND].all() for t in range(6))


@pytest.mark.parametrize("onsets, match", [({9: 1}, "unknown track"), ({1: 2}, "hand track"),
                                           ({3: [(3, 1)]}, "start <= end"), ({3: -1}, "non-negative")])
def test_bad_onsets(onsets, match):
    with pytest.raises(MaskAttnError, match=match):
        dynamic_prior(TINY, {1}, onsets)


def test_bad_instances():
    with pytest.raises(MaskAttnError, match="every mask of size"):
        InstanceMasks({0: {1: np.zeros((4, 4), bool)}, 1: {1: np.zeros((5, 4), bool)}})
    with pytest.raises(MaskAttnError, match="binary mask"):
        InstanceMasks({0: {1: np.full((4, 4), 7)}})
    with pytest.raises(MaskAttnError, match="below num_frames"):
        InstanceMasks({5: {1: np.zeros((4, 4), bool)}}, num_frames=3)
    with pytest.raises(MaskAttnError, match="category name"):
        InstanceMasks({0: {1: HAND}}, names={1: "hand"}).resolve(["spoon"])
    assert InstanceMasks({0: {1: HAND, 2: CUP}}, names={1: "left hand", 2: "cup"}).resolve(["hand", "2"]) == {1, 2}


# ------------------------------------------------------------------ onsets from S-P-O, prompts
def test_spo_onsets():
    clips = [{"start": 1.0, "end": 2.0, "subject": "hand", "predicate": "Pick-Up", "object": "cup"},
             {"start": 1.5, "end": 3.0, "subject": "hand", "predicate": "pour", "object": "cup"},
             {"start": 4.0, "end": 5.0, "subject": "hand", "predicate": "look_at", "object": "bowl"},
             {"start": 6.0, "end": 7.0, "subject": "hand", "predicate": "open", "object": "drawer"}]
    names = {3: "cup", 5: "bowl", 6: "drawer_1", 7: "drawer_2"}
    assert onsets_from_spo(clips, names, fps=10, units="seconds") == {3: [(10, 30)], 6: [(60, 70)], 7: [(60, 70)]}
    with pytest.raises(MaskAttnError, match="fps"):
        onsets_from_spo(clips, names, units="seconds")
    with pytest.raises(MaskAttnError, match="without 'object'"):
        onsets_from_spo([{"start": 0, "end": 1, "predicate": "open"}], names)


def test_prompts_validate_and_convert():
    recs = [{"track_id": 3, "name": "cup", "box": [10, 20, 30, 40], "frame": 2},
            {"track_id": 1, "name": "hand", "points": [[5, 6]], "frame": 0}]
    sam2 = to_sam2_calls(recs)
    assert sam2[0] == {"frame_idx": 2, "obj_id": 3, "box": [10.0, 20.0, 40.0, 60.0]}
    assert sam2[1]["labels"] == [1]
    sam3 = to_sam3_requests(recs, size=(100, 200))
    assert sam3[0]["bounding_boxes"] == [[0.05, 0.2, 0.15, 0.4]] and sam3[1]["points"] == [[0.025, 0.06]]
    for bad, field in [({"track_id": 0, "name": "x", "box": [0, 0, 1, 1]}, "track_id"),
                       ({"track_id": 1, "name": "x"}, "box/points"),
                       ({"track_id": 1, "name": "x", "box": [0, 0, -1, 1]}, "box"),
                       ({"track_id": 1, "name": "x", "box": [0, 0, 1, 1], "colour": 1}, "fields")]:
        with pytest.raises(MaskAttnError, match=f"record 0: {field}"):
            validate_prompts([bad])
    with pytest.raises(MaskAttnError, match="inside the"):
        validate_prompts([{"track_id": 1, "name": "x", "box": [190, 0, 20, 10]}], size=(100, 200))


# ------------------------------------------------------------------ I/O round trips and bad files
def _instances(seed=0, T=4):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 4, size=(T, H, W))  # disjoint masks, so palette PNGs are lossless
    return InstanceMasks({t: {i: labels[t] == i for i in (1, 2, 3) if (labels[t] == i).any()} for t in range(T)},
                         names={1: "hand", 2: "hand", 3: "cup"})


def _same(a: InstanceMasks, b: InstanceMasks):
    assert a.num_frames == b.num_frames and a.track_ids == b.track_ids
    for t in range(a.num_frames):
        assert set(a.masks.get(t, {})) == set(b.masks.get(t, {}))
        for tid, m in a.masks.get(t, {}).items():
            assert np.array_equal(m, b.masks[t][tid])


@pytest.mark.parametrize("fmt", ["davis", "folders", "sam3", "coco"])
def test_instance_round_trips(tmp_path, fmt):
    inst = _instances()
    write = {"davis": io.write_davis, "folders": io.write_object_folders, "sam3": io.write_sam3,
             "coco": io.write_coco_rle}[fmt]
    target = tmp_path / ("masks.json" if fmt == "coco" else "masks")
    write(inst, target)
    back = io.read_instances(target, names=inst.names)
    _same(inst, back)
    if fmt == "coco":
        assert back.names == inst.names


def test_prior_round_trips(tmp_path):
    D = np.random.default_rng(1).random((3, H, W)) < 0.4
    io.write_prior_pngs(D, tmp_path / "png")
    assert set(np.unique(np.asarray(Image.open(tmp_path / "png" / "00000.png")))) <= {0, 255}
    assert np.array_equal(io.read_prior_pngs(tmp_path / "png"), D)
    io.write_prior_safetensors(D, tmp_path / "d.safetensors")
    assert np.array_equal(io.read_prior_safetensors(tmp_path / "d.safetensors"), D)


def test_bad_mask_files(tmp_path):
    (tmp_path / "rgb").mkdir()
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "rgb" / "00000.png")
    with pytest.raises(MaskAttnError, match="palette"):
        io.read_davis(tmp_path / "rgb")
    (tmp_path / "obj" / "001").mkdir(parents=True)
    Image.fromarray(np.full((4, 4), 128, np.uint8)).save(tmp_path / "obj" / "001" / "00000.png")
    with pytest.raises(MaskAttnError, match="00000.png with values"):
        io.read_object_folders(tmp_path / "obj")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "00000.png").write_bytes(b"not a png")
    with pytest.raises(MaskAttnError, match="readable PNG"):
        io.read_prior_pngs(tmp_path / "bad")
    (tmp_path / "sizes").mkdir()
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "sizes" / "00000.png")
    Image.fromarray(np.zeros((5, 4), np.uint8)).save(tmp_path / "sizes" / "00001.png")
    with pytest.raises(MaskAttnError, match="one size"):
        io.read_prior_pngs(tmp_path / "sizes")
    coco = {"annotations": [{"id": 1, "category_id": 9, "segmentations": [None]}], "categories": [{"id": 1, "name": "hand"}]}
    (tmp_path / "c.json").write_text(json.dumps(coco))
    with pytest.raises(MaskAttnError, match="category for every track"):
        io.read_coco_rle(tmp_path / "c.json")


def test_writers_leave_nothing_half_written(tmp_path, monkeypatch):
    inst = _instances(T=5)
    calls = {"n": 0}
    real_save = Image.Image.save

    def flaky_save(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        return real_save(self, *a, **k)

    monkeypatch.setattr(Image.Image, "save", flaky_save)
    with pytest.raises(OSError, match="disk full"):
        io.write_davis(inst, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(Image.Image, "save", real_save)
    io.write_davis(inst, tmp_path / "out")
    with pytest.raises(MaskAttnError, match="empty or new output folder"):
        io.write_davis(inst, tmp_path / "out")
