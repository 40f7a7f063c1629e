"""One frame-index rule for frames, masks and instance folders: the number a name ends in (issue 13, rows 2 and 6)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from maskattn import MaskAttnError
from maskattn.frameindex import numbered
from maskattn.cli.main import main
from maskattn.prior.io import read_davis, read_prior_pngs, write_prior_pngs
from maskattn.recon.plan.frames import FrameSource

N = 12


def _frames(folder, name):
    """Frame k is filled with the value 10·k, so any mix-up shows in the pixels."""
    folder.mkdir(parents=True)
    for k in range(N):
        cv2.imwrite(str(folder / name(k)), np.full((8, 8, 3), 10 * k, np.uint8))
    return folder


@pytest.mark.parametrize("name", [lambda k: f"{k}.png", lambda k: f"{k:05d}.png", lambda k: f"frame_{k}.jpg"],
                         ids=["unpadded", "padded", "prefixed"])
def test_frames_are_ordered_by_number_not_by_name(tmp_path, name):
    src = FrameSource(_frames(tmp_path / "f", name))
    assert src.numbers == list(range(N))
    assert [int(src[k][0, 0, 0]) for k in range(N)] == [10 * k for k in range(N)]


def test_unpadded_masks_are_read_in_numeric_order(tmp_path):
    D = np.zeros((N, 4, 4), bool)
    for k in range(N):
        D[k].flat[k % 16] = True  # frame k's mask has pixel k set
    write_prior_pngs(D, tmp_path / "padded")
    (tmp_path / "unpadded").mkdir()
    for p in (tmp_path / "padded").glob("*.png"):
        shutil.copy(p, tmp_path / "unpadded" / f"{int(p.stem)}.png")
    assert np.array_equal(read_prior_pngs(tmp_path / "unpadded"), D)


def test_a_missing_davis_frame_is_refused_not_read_as_empty(tmp_path):
    from maskattn.prior.instances import InstanceMasks
    from maskattn.prior.io import write_davis

    hand = np.zeros((4, 4), bool)
    hand[0, 0] = True
    write_davis(InstanceMasks({t: {1: hand} for t in range(5)}, names={1: "hand"}), tmp_path / "d")
    (tmp_path / "d" / "00002.png").unlink()
    with pytest.raises(MaskAttnError, match="frame 2 missing"):
        read_davis(tmp_path / "d")


def test_unpadded_frames_with_padded_masks_pair_by_number_end_to_end(tmp_path):
    """ffmpeg's %d names (0.png … 11.png) with the prior's 00000.png …: each frame gets its own mask."""
    s = tmp_path / "s"
    assert main(["synth", "--out", str(s), "--num-frames", str(N), "--size", "16", "24"]) == 0
    for p in (s / "frames").glob("*.png"):
        p.rename(p.with_name(f"{int(p.stem)}.png"))
    src = FrameSource(s / "frames")
    assert [f.name for f in src.files][:3] == ["0.png", "1.png", "2.png"] and src.files[10].name == "10.png"
    D = np.zeros((N, 16, 24), bool)
    D[:, :3, :3] = True
    write_prior_pngs(D, tmp_path / "m")
    assert main(["reconstruct", "--model", "simulated", "--frames", str(s / "frames"), "--masks", str(tmp_path / "m"), "--chunk", "8",
                 "--overlap", "4", "--out", str(tmp_path / "r")]) == 0


@given(nums=st.lists(st.integers(0, 10**6), min_size=1, max_size=30, unique=True), pad=st.integers(0, 8),
       prefix=st.sampled_from(["", "frame_", "img-", "x1_"]), data=st.data())
def test_numbered_orders_by_the_trailing_number_whatever_the_padding(nums, pad, prefix, data):
    names = [Path(f"{prefix}{n:0{pad}d}.png") for n in data.draw(st.permutations(nums))]
    assert [n for _, n in numbered(names)] == sorted(nums)
