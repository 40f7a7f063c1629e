"""Writers that never leave half-written output: write to a temporary name in the same folder, then rename.

What they leave has the modes any other file would have under the current umask (0644 / 0755 with the
usual 022), not the private 0600 / 0700 of temporary files. Leftover temporaries of the same target
from an earlier, killed run (``.<name>.*.part*``) are removed when that target is written again.

Example::

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "a.txt") as tmp:
    ...     _ = tmp.write_text("done")
    >>> (d / "a.txt").read_text(), sorted(p.name for p in d.iterdir())
    ('done', ['a.txt'])
"""

from __future__ import annotations

import errno
import os
import shutil
import stat
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

from maskattn.errors import MaskAttnError, WriteError

__all__ = ["atomic_path", "atomic_dir", "check_replaceable", "current_umask", "remove_stale_parts", "write_failed",
           "is_write_failure", "replace_entries", "WRITE_ERRNOS", "MARKER"]

_umask_lock = threading.Lock()

MARKER = ".maskattn-output"  # in a folder output: the command that wrote it (only that command replaces it)


def check_replaceable(path, kind: str) -> None:
    """Refuse to replace ``path`` unless it is new, empty, or a folder that ``kind`` wrote before (its marker
    file ``.maskattn-output`` says so): a folder output never replaces anything else.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "notes.txt").write_text("mine")
    >>> try:
    ...     check_replaceable(d, "maskattn synth")
    ... except MaskAttnError as err:
    ...     print(err.expected)
    a folder that maskattn synth wrote before (with its .maskattn-output marker), to replace it
    """
    path = Path(path)
    if not path.is_dir() or not any(path.iterdir()):
        return
    try:
        mark = (path / MARKER).read_text().strip()
    except (OSError, UnicodeDecodeError):
        mark = None
    if mark != kind:
        raise MaskAttnError(f"a folder that {kind} wrote before (with its {MARKER} marker), to replace it",
                            got=f"{path}, " + (f"written by {mark}" if mark else "which no maskattn command of its kind "
                                               "wrote (files of your own, or an input)"),
                            fix="choose a new or empty output folder; maskattn replaces only a folder it wrote")


# what the OS answers when a write cannot go on (disk full, quota, file too large, read-only, I/O): with a path, the
# command-line error names it and its free space (maskattn.cli.main.main)
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO})


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def is_write_failure(err: BaseException) -> bool:
    """Whether ``err`` is the OS refusing a write: an ``OSError``, or safetensors' ``SafetensorError`` wrapping
    one (its save reports a full disk as ``IoError(Os { code: 28, … })``)."""
    if isinstance(err, OSError):
        return True
    return type(err).__name__ == "SafetensorError" and "IoError" in str(err)


def write_failed(path, err: BaseException) -> WriteError:
    """The ``WriteError`` (a ``MaskAttnError``) of a write of ``path`` that the OS refused, naming the free space of its filesystem.

    >>> import errno, tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> e = write_failed(d / "fused.ply", OSError(errno.ENOSPC, "No space left on device"))
    >>> e.expected.startswith(f"a write of {d / 'fused.ply'}"), "free of" in e.got
    (True, True)
    """
    path = Path(path)
    where = next((p for p in (path, *path.parents) if p.exists()), None)
    try:
        usage = shutil.disk_usage(where if where is not None else ".")
        free = f"{_size(usage.free)} free of {_size(usage.total)} on its filesystem"
    except OSError:
        free = "the free space of its filesystem unknown"
    fault = WriteError(f"a write of {path} that the filesystem accepts (the previous output, if any, is kept as it was)",
                       got=f"{err} ({free})",
                       fix="free space there, or check that the folder is writable, or choose another output path; "
                           "then rerun the same command")
    fault.errno, fault.filename = getattr(err, "errno", None), str(path)
    return fault


def current_umask() -> int:
    """The process umask (read by setting and restoring it, under a lock)."""
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def remove_stale_parts(path) -> list[Path]:
    """Remove the temporaries ``.<name>.*.part*`` (and ``.<name>.old``) an interrupted write of ``path`` left."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    removed = []
    for p in path.parent.glob(f".{path.name}.*"):
        if ".part" in p.name[len(path.name) + 2:] or p.name == f".{path.name}.old":
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _chmod_tree(root: Path, umask: int) -> None:
    os.chmod(root, 0o777 & ~umask)
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            os.chmod(os.path.join(dirpath, d), 0o777 & ~umask)
        for f in filenames:
            p = os.path.join(dirpath, f)
            if stat.S_IMODE(os.lstat(p).st_mode) == 0o600:  # a mkstemp file inside: give it the usual mode
                os.chmod(p, 0o666 & ~umask)


@contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is deleted."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_parts(path)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part" + path.suffix, dir=path.parent)
    except OSError as err:
        raise write_failed(path, err) from err
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except Exception as err:
        if is_write_failure(err) and not isinstance(err, MaskAttnError):  # an inner writer's WriteError passes as it is
            raise write_failed(path, err) from err
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def atomic_dir(path, overwrite: bool = False, marker: str | None = None):
    """Yield a temporary folder beside ``path``; on success it becomes ``path``, on error it is removed.

    An existing non-empty ``path`` is refused unless ``overwrite``; then it is replaced only after the new
    folder is complete. ``marker``: the writer's name, recorded in the folder (``MARKER``); with it, an
    existing folder is replaced only when it holds that same marker (``check_replaceable``).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise MaskAttnError("an output folder", got=f"{path}, which is a file", fix="choose another output folder")
    if path.exists() and any(path.iterdir()) and not overwrite:
        raise MaskAttnError("an empty or new output folder", got=f"{path} with files in it",
                            fix="choose another output folder, or pass --overwrite")
    if marker is not None:
        check_replaceable(path, marker)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_parts(path)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    except OSError as err:
        raise write_failed(path, err) from err
    try:
        yield tmp
        if marker is not None:
            (tmp / MARKER).write_text(marker + "\n")
        _chmod_tree(tmp, current_umask())
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            try:
                os.replace(tmp, path)
            except OSError:
                os.replace(old, path)  # put the previous folder back
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except Exception as err:
        if is_write_failure(err) and not isinstance(err, MaskAttnError):  # an inner writer's WriteError passes as it is
            raise write_failed(path, err) from err
        raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def replace_entries(folder, stage, new, old) -> None:
    """Move the entries ``new`` of the folder ``stage`` into ``folder``, after moving its entries ``old`` (names, all
    of the same filesystem) aside; if any move fails, what was there is put back. Folders among ``old`` must be
    replaceable by ``check_replaceable`` (the caller checks, before any work).

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp()); s = d / ".stage"; s.mkdir()
    >>> _ = (d / "a.txt").write_text("old a"); _ = (d / "b.txt").write_text("old b"); _ = (s / "a.txt").write_text("new a")
    >>> replace_entries(d, s, ["a.txt"], ["a.txt", "b.txt"])
    >>> sorted((p.name, p.read_text()) for p in d.iterdir() if p.is_file())
    [('a.txt', 'new a')]
    """
    folder, stage = Path(folder), Path(stage)
    aside = Path(tempfile.mkdtemp(prefix=".aside.", suffix=".part", dir=folder))
    moved, placed = [], []
    try:
        for name in old:
            if (folder / name).exists() or (folder / name).is_symlink():
                os.replace(folder / name, aside / name)
                moved.append(name)
        for name in new:
            os.replace(stage / name, folder / name)
            placed.append(name)
    except OSError as err:
        for name in placed:  # undo: the new entries out, the old ones back
            target = folder / name
            shutil.rmtree(target) if target.is_dir() and not target.is_symlink() else target.unlink(missing_ok=True)
        for name in moved:
            os.replace(aside / name, folder / name)
        shutil.rmtree(aside, ignore_errors=True)
        raise write_failed(folder, err) from err
    shutil.rmtree(aside, ignore_errors=True)
