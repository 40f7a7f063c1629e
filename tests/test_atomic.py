"""Atomic writers leave umask-respecting modes and clean up what a killed run left (issue 13, rows 7 and 9)."""

from __future__ import annotations

import os
import stat

import pytest

from maskattn.atomic import atomic_dir, atomic_path


@pytest.fixture(params=[0o022, 0o077, 0o002])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def test_files_and_folders_get_the_modes_the_umask_gives(tmp_path, umask):
    with atomic_path(tmp_path / "a.txt") as tmp:
        tmp.write_text("x")
    with atomic_dir(tmp_path / "d") as tmp:
        (tmp / "sub").mkdir()
        with atomic_path(tmp / "sub" / "f.bin") as t2:  # a mkstemp file inside the folder
            t2.write_bytes(b"1")
    plain = tmp_path / "plain.txt"
    plain.write_text("x")  # what an ordinary open() gives under this umask: the independent expectation
    os.mkdir(tmp_path / "plain_dir")
    assert _mode(tmp_path / "a.txt") == _mode(plain) == 0o666 & ~umask
    assert _mode(tmp_path / "d") == _mode(tmp_path / "d" / "sub") == _mode(tmp_path / "plain_dir")
    assert _mode(tmp_path / "d" / "sub" / "f.bin") == _mode(plain)


def test_leftovers_of_a_killed_write_are_removed_by_the_next_write(tmp_path):
    (tmp_path / ".a.txt.k3j2.part.txt").write_text("half")
    (tmp_path / ".d.x8.part").mkdir()
    (tmp_path / ".d.x8.part" / "00000.png").write_bytes(b"half")
    (tmp_path / ".a.txt.keep").write_text("not ours")  # not a temporary of ours: stays
    with atomic_path(tmp_path / "a.txt") as tmp:
        tmp.write_text("done")
    with atomic_dir(tmp_path / "d") as tmp:
        (tmp / "f").write_text("done")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".a.txt.keep", "a.txt", "d"]
