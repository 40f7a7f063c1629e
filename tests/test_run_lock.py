"""One writer per run folder (issue 28, point 4): `reconstruct` holds a lock on its --out; a second writer is
refused at once naming the holder, a stale lock (its owner known gone) is taken over saying so, and the readers
(eval, view, export, compare) refuse a folder that is being written or whose write was cut short.

The holder is a real second process that takes the lock with ``run_lock`` and waits. Twins: with the lock
monkeypatched away the second writer proceeds; the same readers read the folder once the lock is gone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import maskattn
from maskattn.cli.main import main
from maskattn.errors import MaskAttnError
from maskattn.owner import owner_gone, read_owner
from maskattn.recon import runlock
from maskattn.recon.runlock import LOCK_NAME, check_not_written, run_lock

SRC = str(Path(maskattn.__file__).parents[1])


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A synth folder and one finished, evaluated run of it."""
    d = tmp_path_factory.mktemp("lock")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "12", "--size", "16", "24"]) == 0
    argv = ["reconstruct", "--model", "simulated", "--frames", str(d / "s" / "frames"), "--variant", "none", "--chunk", "8", "--overlap", "4"]
    assert main(argv + ["--out", str(d / "run")]) == 0
    assert main(["eval", str(d / "run")]) == 0
    return d, argv


@contextlib.contextmanager
def held_elsewhere(folder: Path):
    """Another live process of this machine holding ``folder``'s lock for the block."""
    code = ("import sys; from maskattn.recon.runlock import run_lock\n"
            f"with run_lock({str(folder)!r}):\n    print('held', flush=True); sys.stdin.read()\n")
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc.pid
    finally:
        proc.stdin.close()
        proc.wait(timeout=60)


def dead_pid() -> int:
    """The pid of a process of this machine that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _copy(made, tmp_path) -> Path:
    return Path(shutil.copytree(made[0] / "run", tmp_path / "run"))


def test_a_second_writer_is_refused_at_once_naming_the_holder(made, tmp_path, capsys):
    d, argv = made
    out = tmp_path / "new"
    with held_elsewhere(out) as pid:
        capsys.readouterr()
        assert main(argv + ["--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"pid {pid} on host {socket.gethostname()} since " in err and "Fix: wait for that run" in err, err
        assert not (out / "chunks").exists() and not (out / "summary.json").exists()  # refused before any work
        assert (out / LOCK_NAME).exists()  # the holder's lock is left alone
    assert not (out / LOCK_NAME).exists()  # the holder released it
    assert main(argv + ["--out", str(out)]) == 0  # and the folder is free again


def test_twin_without_the_lock_the_second_writer_proceeds(made, tmp_path, monkeypatch):
    d, argv = made
    out = tmp_path / "new"
    monkeypatch.setattr(runlock, "run_lock", lambda folder: contextlib.nullcontext())
    monkeypatch.setattr(runlock, "check_no_live_writer", lambda folder: None)  # the early check of the rerun rule
    with held_elsewhere(out):
        assert main(argv + ["--out", str(out)]) == 0
        assert (out / "summary.json").exists()  # written beside the other writer: what the lock prevents


def test_a_stale_lock_is_taken_over_saying_so(made, tmp_path, capsys):
    d, argv = made
    out = tmp_path / "new"
    out.mkdir()
    pid = dead_pid()
    (out / LOCK_NAME).write_text(f"{socket.gethostname()} {pid} 2026-01-01T00:00:00+00:00\n")
    with pytest.warns(UserWarning, match=f"took over the lock of pid {pid} on host .* which is gone"):
        assert main(argv + ["--out", str(out)]) == 0
    assert (out / "summary.json").exists() and not (out / LOCK_NAME).exists()
    assert not list(out.glob(f"{LOCK_NAME}*"))  # nothing of the old lock is left either


def test_another_machines_lock_is_never_taken_for_stale(made, tmp_path, capsys):
    """Whether another host's process runs cannot be told from here: refused, and the fix says how to clear it."""
    d, argv = made
    out = tmp_path / "new"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"not-{socket.gethostname()} {dead_pid()} 2026-01-01T00:00:00+00:00\n")
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"on host not-{socket.gethostname()}" in err and f"delete {out / LOCK_NAME}" in err, err


def test_the_lock_is_released_when_the_run_fails(made, tmp_path, capsys):
    d, argv = made
    out = tmp_path / "new"
    assert main(argv[:-4] + ["--chunk", "2", "--overlap", "1", "--out", str(out)]) == 2  # refused inside the lock
    assert not (out / LOCK_NAME).exists()


def test_run_lock_is_reentrant_in_one_process_and_exclusive_across(tmp_path):
    with run_lock(tmp_path):
        with run_lock(tmp_path):
            check_not_written(tmp_path)  # this process writes it: its own reads are allowed
        assert (tmp_path / LOCK_NAME).exists()  # the outer block still holds it
        assert read_owner(tmp_path / LOCK_NAME).is_me()
    assert not (tmp_path / LOCK_NAME).exists()


@pytest.mark.parametrize("reader", ["eval", "view", "export", "compare"])
def test_readers_refuse_a_folder_being_written(made, tmp_path, capsys, reader):
    run = _copy(made, tmp_path)
    argv = {"eval": ["eval", str(run)], "view": ["view", str(run), "--rrd", str(tmp_path / "r.rrd")],
            "export": ["export", str(run), "--colmap", str(tmp_path / "colmap")],
            "compare": ["compare", str(run)]}[reader]
    if reader == "view":
        pytest.importorskip("rerun")
    with held_elsewhere(run) as pid:
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"is being written by pid {pid}" in err and "wait for that run to finish" in err, err
        assert not (tmp_path / "r.rrd").exists() and not (tmp_path / "colmap").exists()
    assert main(argv) == 0  # twin: the same reader, once the writer is done


def test_readers_refuse_a_folder_whose_write_was_cut_short(made, tmp_path, capsys):
    run = _copy(made, tmp_path)
    (run / LOCK_NAME).write_text(f"{socket.gethostname()} {dead_pid()} 2026-01-01T00:00:00+00:00\n")
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert "was cut short" in err and f"rerun the same `maskattn reconstruct` into {run}" in err, err
    with pytest.raises(MaskAttnError, match="cut short"):
        check_not_written(run)
    (run / LOCK_NAME).unlink()
    check_not_written(run)  # twin


def test_owner_rule_is_the_one_the_fusion_runs_use(tmp_path):
    """The spill runs and the lock judge an owner by one function: a live local pid is alive, a dead one gone,
    another host's never gone, a missing or garbled record gone."""
    from maskattn.recon.fusion import runs as voxelruns

    assert voxelruns.owner_gone is owner_gone and runlock.owner_gone is owner_gone
    p = tmp_path / "owner"
    for text, gone in [(f"{socket.gethostname()} {os.getpid()}", False), (f"{socket.gethostname()} {dead_pid()}", True),
                       (f"elsewhere {dead_pid()}", False), ("garbled", True), ("", True),
                       (f"{socket.gethostname()} 99999999999999999999", True)]:
        p.write_text(text)
        assert owner_gone(read_owner(p)) is gone, text


def test_a_lock_of_another_pid_namespace_is_never_taken_over(made, tmp_path, capsys):
    """Two containers sharing a volume and a hostname: the other's pid means nothing here, so its lock is not
    taken for stale (issue 39 point 3), whether or not that pid runs here."""
    from maskattn.owner import _boot

    d, argv = made
    out = tmp_path / "new"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{socket.gethostname()} {dead_pid()} 2026-01-01T00:00:00+00:00 pid:[1] {_boot()}\n")
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "held by pid" in err and "another container's" in err, err
    assert not (out / "summary.json").exists()


def test_twin_a_lock_of_this_pid_namespace_whose_pid_is_gone_is_taken_over(made, tmp_path):
    from maskattn.owner import _boot, _pidns

    d, argv = made
    out = tmp_path / "new"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{socket.gethostname()} {dead_pid()} 2026-01-01T00:00:00+00:00 {_pidns()} {_boot()}\n")
    with pytest.warns(UserWarning, match="took over the lock"):
        assert main(argv + ["--out", str(out)]) == 0


def test_a_lock_of_an_earlier_boot_is_taken_over(made, tmp_path):
    """Every process of an earlier boot is gone, whatever its pid names now (here: this very live process)."""
    from maskattn.owner import _boot, _pidns

    if _boot() == "-":
        pytest.skip("no boot id on this system")
    d, argv = made
    out = tmp_path / "new"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{socket.gethostname()} {os.getppid()} 2026-01-01T00:00:00+00:00 {_pidns()} "
                                 "00000000-0000-0000-0000-000000000000\n")
    with pytest.warns(UserWarning, match="took over the lock"):
        assert main(argv + ["--out", str(out)]) == 0
