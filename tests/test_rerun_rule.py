"""`maskattn reconstruct`'s rerun rule (issue 38 point 5, issue 39 points 3, 8, 9): nothing of the user's is replaced
or lost. An identical rerun keeps what it wrote (metrics.json and reprojection.png included); other options are
refused naming the option unless --overwrite; a folder it did not write is never written; a rerun under
--overwrite is built beside the old run and swapped in only once complete, so a Ctrl-C or a full disk leaves the old
run whole and readable; a lock that cannot be written leaves nothing behind. Each with its twin.
"""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest

from maskattn.cli.main import main


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("rerun")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "16", "--size", "16", "24", "--motion", "walk"]) == 0
    argv = ["reconstruct", "--model", "simulated", "--frames", str(d / "s" / "frames"), "--variant", "none",
            "--chunk", "8", "--overlap", "4", "--stitch", "centers"]
    assert main(argv + ["--out", str(d / "run")]) == 0
    assert main(["eval", str(d / "run")]) == 0
    return d, argv


def _copy(made, tmp_path) -> Path:
    return Path(shutil.copytree(made[0] / "run", tmp_path / "run"))


def _state(run: Path) -> dict:
    """Every file of the folder with its bytes (what must survive untouched)."""
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def test_an_identical_rerun_keeps_the_run_and_its_metrics(made, tmp_path, capsys):
    d, argv = made
    run = _copy(made, tmp_path)
    before = _state(run)
    assert "metrics.json" in before and "reprojection.png" in before
    capsys.readouterr()
    assert main(argv + ["--out", str(run)]) == 0
    out = capsys.readouterr().out
    assert "reused 3 of 3 saved chunks" in out and "unchanged: kept" in out, out
    assert _state(run) == before  # byte for byte, metrics.json and reprojection.png included
    assert main(["compare", str(run)]) == 0  # and the metrics are still the run's own
    assert not list(tmp_path.glob(".run.maskattn-*"))  # no staging folder left beside it


def test_other_options_are_refused_naming_them_and_nothing_is_touched(made, tmp_path, capsys):
    d, argv = made
    run = _copy(made, tmp_path)
    before = _state(run)
    capsys.readouterr()
    assert main(argv + ["--chunk", "10", "--overlap", "5", "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "--chunk 8 → 10" in err and "--overlap 4 → 5" in err and "--overwrite" in err, err
    assert _state(run) == before
    # twin: with --overwrite the new run replaces the old one, whole
    assert main(argv + ["--chunk", "10", "--overlap", "5", "--out", str(run), "--overwrite"]) == 0
    s = json.loads((run / "summary.json").read_text())
    assert s["chunk"] == 10 and not (run / "metrics.json").exists()
    assert main(["eval", str(run)]) == 0


@pytest.mark.parametrize("overwrite", [[], ["--overwrite"]])
def test_a_folder_it_did_not_write_is_never_written(made, tmp_path, capsys, overwrite):
    d, argv = made
    mine = tmp_path / "mine"
    mine.mkdir()
    for name in ("fused.ply", "metrics.json", "summary.json"):
        (mine / name).write_text(f"the user's own {name}")
    before = _state(mine)
    capsys.readouterr()
    assert main(argv + ["--out", str(mine), *overwrite]) == 2
    err = capsys.readouterr().err
    assert "did not write" in err and "fused.ply" in err, err
    assert _state(mine) == before and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_twin_an_empty_folder_is_written(made, tmp_path):
    d, argv = made
    (tmp_path / "empty").mkdir()
    assert main(argv + ["--out", str(tmp_path / "empty")]) == 0
    assert (tmp_path / "empty" / "summary.json").exists()


def _interrupt_after_the_chunks(monkeypatch):
    from maskattn.recon import pipeline

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "stitch", stop)


def _disk_full_at_the_map(monkeypatch):
    from maskattn.io import ply

    def full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ply, "write_ply_blocks", full)


@pytest.mark.parametrize("fault, rc", [(_interrupt_after_the_chunks, 130), (_disk_full_at_the_map, 2)])
def test_a_failed_rerun_under_overwrite_leaves_the_old_run_whole(made, tmp_path, monkeypatch, capsys, fault, rc):
    d, argv = made
    run = _copy(made, tmp_path)
    before = _state(run)
    other = argv + ["--noise", "0.3", "--out", str(run), "--overwrite"]
    with monkeypatch.context() as m:
        fault(m)
        assert main(other) == rc
    assert _state(run) == before  # the old run, byte for byte
    assert main(["eval", str(run)]) == 0 and main(["compare", str(run)]) == 0  # and readable
    capsys.readouterr()
    # the same command continues the new run from what it saved beside, then swaps it in
    assert main(other) == 0
    out = capsys.readouterr().out
    assert "reused 3 of 3 saved chunks" in out and "replaced the run" in out, out
    assert json.loads((run / "summary.json").read_text())["options"]["noise"] == 0.3


def test_a_lock_that_cannot_be_written_leaves_nothing(made, tmp_path, monkeypatch, capsys):
    from maskattn.recon import runlock

    d, argv = made

    def full():
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runlock, "owner_line", full)
    assert main(argv + ["--out", str(tmp_path / "new")]) == 2
    assert "No space left" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no folder, no empty lock
    run = _copy(made, tmp_path)
    before = _state(run)
    assert main(argv + ["--noise", "0.3", "--out", str(run), "--overwrite"]) == 2
    assert _state(run) == before and sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    monkeypatch.undo()
    assert main(["eval", str(run)]) == 0  # twin: the intact run reads (no empty lock calls it cut short)


def test_the_resume_line_counts_the_chunks_found_saved(made, tmp_path, capsys):
    d, argv = made
    run = _copy(made, tmp_path)
    (run / "summary.json").unlink()  # a run cut short after two chunks
    (run / "chunks" / "chunk_002.safetensors").unlink()
    capsys.readouterr()
    assert main(argv + ["--out", str(run)]) == 0
    out = capsys.readouterr().out
    assert "reused 2 of 2 saved chunks, recomputed 0 that differ, computed 1 new (3 chunks in all)" in out, out


def test_a_chunks_symlink_does_not_let_a_rerun_write_another_run(made, tmp_path, capsys):
    d, argv = made
    run, victim = _copy(made, tmp_path), Path(shutil.copytree(made[0] / "run", tmp_path / "victim"))
    before = _state(victim)
    (run / "summary.json").unlink()  # cut short: it would be continued in place
    shutil.rmtree(run / "chunks")
    (run / "chunks").symlink_to(victim / "chunks")
    capsys.readouterr()
    assert main(argv + ["--noise", "0.3", "--out", str(run), "--overwrite"]) == 2
    assert "symbolic link" in capsys.readouterr().err
    assert _state(victim) == before


def test_a_fifo_among_the_frames_is_refused_not_waited_on(made, tmp_path, capsys):
    import os
    import signal

    d, argv = made
    frames = Path(shutil.copytree(d / "s" / "frames", tmp_path / "frames"))
    assert main([*argv[:4], str(frames), *argv[5:], "--synthetic", str(d / "s"), "--out", str(tmp_path / "twin")]) == 0  # twin: the regular frames
    last = sorted(frames.iterdir())[-1]
    last.unlink()
    os.mkfifo(last)
    old = signal.signal(signal.SIGALRM, lambda *a: (_ for _ in ()).throw(TimeoutError("reconstruct hung on the FIFO")))
    signal.alarm(20)
    try:
        assert main([*argv[:4], str(frames), *argv[5:], "--synthetic", str(d / "s"), "--out", str(tmp_path / "run")]) == 2
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    err = capsys.readouterr().err
    assert last.name in err and "FIFO" in err, err
    assert not (tmp_path / "run").exists()


def test_export_colmap_overwrite_keeps_files_the_user_added(made, tmp_path, capsys):
    d, argv = made
    run = _copy(made, tmp_path)
    col = tmp_path / "colmap"
    assert main(["export", str(run), "--colmap", str(col)]) == 0
    assert main(["export", str(run), "--colmap", str(col), "--overwrite"]) == 0  # twin: its own export is replaced
    (col / "my_notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["export", str(run), "--colmap", str(col), "--overwrite"]) == 2
    assert "my_notes.txt" in capsys.readouterr().err
    assert (col / "my_notes.txt").read_text() == "mine"
    (col / "my_notes.txt").unlink()
    (col / "sparse" / "0" / "points3D.txt").write_text("edited by hand")  # the export's own file: --overwrite's to replace
    assert main(["export", str(run), "--colmap", str(col), "--overwrite"]) == 0
    assert (col / "sparse" / "0" / "points3D.txt").read_text() != "edited by hand"


@pytest.mark.parametrize("kernel", ["renameat2", "two renames"])
def test_exchange_swaps_two_folders(tmp_path, monkeypatch, kernel):
    from maskattn.recon import rerun

    if kernel == "two renames":
        monkeypatch.setattr(rerun.ctypes, "CDLL", lambda *a, **k: (_ for _ in ()).throw(OSError("no libc")))
    a, b = tmp_path / "run", tmp_path / ".run.maskattn-new"
    a.mkdir(), b.mkdir()
    (a / "x").write_text("old"), (b / "x").write_text("new")
    rerun.exchange(a, b)
    assert (a / "x").read_text() == "new" and (b / "x").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".run.maskattn-new", "run"]


def test_a_swap_cut_between_its_two_renames_puts_the_old_run_back(tmp_path):
    """Where the kernel cannot exchange: a kill after the old run went aside and before the new one came in."""
    from maskattn.recon import rerun

    out = tmp_path / "run"
    aside = tmp_path / ".run.maskattn-old"
    aside.mkdir()
    (aside / "summary.json").write_text("{}")
    rerun._recover(out)
    assert (out / "summary.json").exists() and not aside.exists()


def test_a_run_of_the_previous_version_is_rebuilt_only_with_overwrite(made, tmp_path, capsys):
    """No marker, no options, no digests: refused by the readers (tests/test_run_integrity.py) and by a rerun
    without --overwrite, which names the fix; with it, rebuilt beside and swapped in, then read."""
    d, argv = made
    run = _copy(made, tmp_path)
    for name in (".maskattn-output", ".maskattn-options.json", "chunks/digests.json"):
        (run / name).unlink()
    s = json.loads((run / "summary.json").read_text())
    for key in ("files", "run_sha256", "options", "masks_sha256"):
        s.pop(key, None)
    (run / "summary.json").write_text(json.dumps(s))
    before = _state(run)
    capsys.readouterr()
    assert main(argv + ["--out", str(run)]) == 2
    assert "earlier maskattn" in capsys.readouterr().err and _state(run) == before
    assert main(argv + ["--out", str(run), "--overwrite"]) == 0
    assert main(["eval", str(run)]) == 0
