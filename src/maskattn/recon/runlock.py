"""One writer per run folder: the lock ``maskattn reconstruct`` holds on its ``--out`` while it writes.

The lock is the file ``<run>/.maskattn-writing``, created exclusively, holding its writer's owner record
(``maskattn.owner``: host, pid, since when). A second writer is refused at once, naming the holder; a lock
whose owner is known gone (a killed run of this machine, by ``maskattn.owner``'s rule) is taken over, with
a warning saying so. Readers (``eval``, ``view``, ``export``, ``compare``) call ``check_not_written``: a
folder that is being written — or whose last write was cut short, leaving the lock — is refused, because its
files may belong to two different runs.

    >>> import tempfile, pathlib
    >>> run = pathlib.Path(tempfile.mkdtemp())
    >>> with run_lock(run):
    ...     (run / LOCK_NAME).exists()
    True
    >>> (run / LOCK_NAME).exists()  # released
    False
    >>> _ = (run / LOCK_NAME).write_text("")  # a lock a cut-short write left (no owner recorded)
    >>> try:
    ...     check_not_written(run)
    ... except MaskAttnError as err:
    ...     print(err.expected)
    a run folder no `maskattn reconstruct` is writing
"""

from __future__ import annotations

import os
import warnings
from contextlib import contextmanager
from pathlib import Path

from maskattn.errors import MaskAttnError
from maskattn.owner import owner_gone, owner_line, read_owner

__all__ = ["LOCK_NAME", "run_lock", "check_not_written", "check_no_live_writer"]

LOCK_NAME = ".maskattn-writing"

_held: dict[Path, int] = {}  # lock path → nesting depth, for the locks this process holds


def _create(lock: Path) -> bool:
    """Create ``lock`` with this process's record unless it exists; True when this call made it."""
    try:
        fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    try:
        with os.fdopen(fd, "w") as f:
            f.write(owner_line())
    except BaseException as err:  # a lock that cannot be written (a full disk) is not left behind, empty
        lock.unlink(missing_ok=True)
        if isinstance(err, OSError):
            from maskattn.atomic import write_failed

            raise write_failed(lock, err) from err
        raise
    return True


def _acquire(folder: Path) -> Path:
    lock = folder / LOCK_NAME
    for _ in range(3):  # a takeover that another taker won is retried, then refused
        if _create(lock):
            return lock
        owner = read_owner(lock)
        _refuse_live(folder, lock, owner)
        # known gone: take the lock over, moving it aside first so that of two takers only one wins
        aside = lock.with_name(f"{LOCK_NAME}.{os.getpid()}.stale")
        try:
            os.rename(lock, aside)
        except FileNotFoundError:
            continue
        if read_owner(aside) != owner:  # it was replaced by a live taker between the read and the rename
            try:
                os.link(aside, lock)
            except FileExistsError:
                pass
            aside.unlink(missing_ok=True)
            continue
        aside.unlink(missing_ok=True)
        if _create(lock):
            warnings.warn(f"{folder}: took over the lock of {owner or 'an unknown writer'}, which is gone (its "
                          "write was cut short; the chunks it saved are checked before any is reused)",
                          UserWarning, stacklevel=4)
            return lock
    raise MaskAttnError(f"a run folder no other `maskattn reconstruct` is writing ({folder})",
                        got=f"{lock} taken by another writer while this one started", fix="choose another --out")


def _refuse_live(folder: Path, lock: Path, owner) -> None:
    if not _gone(owner, lock):
        raise MaskAttnError(f"a run folder no other `maskattn reconstruct` is writing ({folder})",
                            got=f"{lock} held by {owner}",
                            fix="wait for that run to finish, or choose another --out; if that process is "
                                "really gone (another machine's, another container's or an older maskattn's cannot "
                                f"be checked from here), delete {lock}")


def check_no_live_writer(folder) -> None:
    """Refuse at once when a live writer holds ``folder``'s lock (what ``run_lock`` would refuse), before any decision
    about the folder's contents is made from files that writer may be writing."""
    lock = Path(folder) / LOCK_NAME
    if lock.exists() and lock.resolve() not in _held:
        _refuse_live(Path(folder), lock, read_owner(lock))


def _gone(owner, lock: Path) -> bool:
    """``owner_gone``, or a record naming this very process for a lock it does not hold (a reused pid)."""
    return owner_gone(owner) or (owner.is_me() and lock.resolve() not in _held)


@contextmanager
def run_lock(folder):
    """Hold ``folder``'s writer lock for the block. Re-entrant within one process: a nested ``run_lock`` on a
    folder this process already holds is a no-op. A missing folder is made, and removed again (with the
    parents made for it) when the block leaves nothing in it: a refused run leaves no trace."""
    folder = Path(folder)
    made = [p for p in [folder, *folder.parents] if not p.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    key = (folder / LOCK_NAME).resolve()
    if key in _held:
        _held[key] += 1
        try:
            yield key
        finally:
            _held[key] -= 1
        return
    try:
        lock = _acquire(folder)
    except BaseException:
        _remove_empty(made)
        raise
    _held[key] = 1
    try:
        yield lock
    finally:
        del _held[key]
        owner = read_owner(lock)
        if owner is not None and owner.is_me():
            lock.unlink(missing_ok=True)
        _remove_empty(made)


def _remove_empty(made: list[Path]) -> None:
    for p in made:  # deepest first; one that holds anything stays, and so do its parents
        try:
            p.rmdir()
        except OSError:
            return


def check_not_written(run, command: str = "reading") -> None:
    """Refuse to read ``run`` while a writer holds its lock, or when a cut-short write left the lock behind."""
    run = Path(run)
    lock = run / LOCK_NAME
    if not lock.exists():
        return
    owner = read_owner(lock)
    if owner is not None and owner.is_me() and lock.resolve() in _held:
        return  # this very process writes it (a reconstruct that reads its own files back)
    if _gone(owner, lock):
        raise MaskAttnError("a run folder no `maskattn reconstruct` is writing",
                            got=f"{lock}: the write by {owner or 'an unknown writer'} was cut short (that process is "
                                "gone), so its files may be of two runs",
                            fix=f"rerun the same `maskattn reconstruct` into {run} to finish it (it resumes from "
                                "the chunks it checks), then retry")
    raise MaskAttnError("a run folder no `maskattn reconstruct` is writing",
                        got=f"{run} is being written by {owner} ({lock})",
                        fix=f"wait for that run to finish, then retry {command}")
