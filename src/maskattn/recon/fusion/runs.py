"""Sorted voxel runs on disk: where a ``VoxelFusion`` with ``spill_dir`` keeps merged voxels beyond its budget.

A run is one file: its voxels' sorted unique packed keys (n int64), then their sums (n × 7 int64,
voxel by voxel). ``slabs`` reads every run back a key range at a time, so the runs can be merged into
one sorted map — or streamed straight into a file — holding one slab in memory, never the whole map:

    >>> import numpy as np, tempfile
    >>> runs = VoxelRuns(tempfile.mkdtemp())
    >>> runs.write(np.array([1, 5]), np.ones((7, 2), np.int64))
    >>> runs.write(np.array([5, 9]), np.ones((7, 2), np.int64))
    >>> [[k.tolist() for k, _ in parts] for parts in runs.slabs(1 << 16)]
    [[[1, 5], [5, 9]]]
    >>> runs.close()

Files are read with plain reads into fresh arrays (not kept mapped), so what a merge has read leaves the
process's memory with the slab. The folder (a fresh one inside ``folder``) is removed by ``close()``, when
the object is collected, or at exit.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.owner import owner_gone, owner_line, read_owner

__all__ = ["VoxelRuns"]

_SAMPLE = 256  # every 256th key of a run is kept in memory, to cut the key range into slabs of equal size
_OWNER = "owner"  # the owner record (maskattn.owner) of the process whose fusion the folder holds


class VoxelRuns:
    """Sorted runs of (packed voxel key, 7 int64 sums) in files under a fresh folder inside ``folder``."""

    def __init__(self, folder):
        folder = self.check_folder(folder)
        try:
            self.dir = Path(tempfile.mkdtemp(prefix=".fusion-runs-", dir=folder))
            (self.dir / _OWNER).write_text(owner_line())
        except OSError as err:
            raise _unwritable(folder, err) from err
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.dir), True)
        self._runs: list[tuple[Path, int]] = []
        self._samples: list[np.ndarray] = []

    @staticmethod
    def check_folder(folder) -> Path:
        """``folder``, made if missing, or a ``MaskAttnError`` if it cannot hold runs (checked before any voxel
        is fused, so a refusal leaves nothing half done)."""
        folder = Path(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise _unwritable(folder, err) from err
        if not os.access(folder, os.W_OK | os.X_OK):
            raise _unwritable(folder, "not writable")
        return folder

    @staticmethod
    def remove_stale(folder) -> list[Path]:
        """Remove the runs folders an interrupted fusion left in ``folder`` (a killed process cannot clean up);
        call it before a new fusion into the same folder starts. Only folders whose owner is known gone are
        removed: written by a process of this machine that no longer runs, or with no owner recorded; a live
        fusion's, or another machine's, stay."""
        stale = [p for p in Path(folder).glob(".fusion-runs-*") if p.is_dir() and not p.is_symlink() and _orphaned(p)]
        for p in stale:
            shutil.rmtree(p, ignore_errors=True)
        return stale

    def __len__(self) -> int:
        return len(self._runs)

    def entries(self) -> int:
        """Voxel entries over all runs (a voxel in several runs counts once per run)."""
        return sum(n for _, n in self._runs)

    def write(self, keys: np.ndarray, sums: np.ndarray) -> None:
        """Add one run: ``keys`` (n,) sorted, each once; ``sums`` (7, n). Written in pieces (bounded copies)."""
        n = len(keys)
        if not n:
            return
        path = self.dir / f"run_{len(self._runs):06d}.bin"
        try:
            with open(path, "wb") as f:
                np.ascontiguousarray(keys, np.int64).tofile(f)
                for a in range(0, n, 1 << 16):
                    np.ascontiguousarray(sums[:, a:a + (1 << 16)].T, np.int64).tofile(f)
        except OSError as err:
            raise MaskAttnError("room to write the fused map's voxel runs", got=f"{path}: {err}",
                                fix="free disk space there, or pass another spill folder") from err
        self._runs.append((path, n))
        self._samples.append(np.array(keys[::_SAMPLE], np.int64))

    def slabs(self, slab: int):
        """Yield, key range by key range in increasing order, the pieces [(keys (m,), sums (7, m))] of every
        run in that range (about ``slab`` entries in all per range; each piece sorted, each key once)."""
        total = self.entries()
        if not total:
            return
        nslab = -(-total // slab)
        if nslab > 1:
            sample = np.sort(np.concatenate(self._samples))
            edges = np.unique(sample[(np.arange(1, nslab) * len(sample)) // nslab])
        else:
            edges = np.empty(0, np.int64)
        cuts = []
        for path, n in self._runs:  # mapped only while searched: a few pages per edge
            try:
                keys = np.memmap(path, np.int64, "r", shape=(n,))
            except (OSError, ValueError) as err:
                raise _gone(f"{path}: {err}") from err
            cuts.append(np.concatenate(([0], np.searchsorted(keys, edges), [n])))
            del keys
        try:
            files = [open(path, "rb") for path, _ in self._runs]
        except OSError as err:
            raise _gone(str(err)) from err
        try:
            for j in range(len(edges) + 1):
                parts = []
                for f, (_, n), c in zip(files, self._runs, cuts):
                    a, b = int(c[j]), int(c[j + 1])
                    if b > a:
                        f.seek(8 * a)
                        keys = np.fromfile(f, np.int64, b - a)
                        f.seek(8 * n + 56 * a)
                        sums = np.fromfile(f, np.int64, 7 * (b - a))
                        if len(keys) != b - a or len(sums) != 7 * (b - a):
                            raise MaskAttnError("complete voxel run files", got=f"{f.name} is shorter than written",
                                                fix="keep the spill folder until the fusion is read")
                        parts.append((keys, sums.reshape(b - a, 7).T.copy()))
                if parts:
                    yield parts
        finally:
            for f in files:
                f.close()

    def close(self) -> None:
        """Remove the runs' folder (also done when the object is collected, or at exit)."""
        self._cleanup()
        self._runs, self._samples = [], []


def _unwritable(folder, why) -> MaskAttnError:
    return MaskAttnError("a writable folder for the fused map's voxel runs", got=f"{folder}: {why}",
                         fix="pass a spill folder you can write to, on a disk with free space")


def _gone(why) -> MaskAttnError:
    return MaskAttnError("the fused map's voxel runs, kept until the fusion is read", got=why,
                         fix="read the fusion before its folder is removed")


def _orphaned(folder: Path) -> bool:
    """Whether the process that made this runs folder is known to be gone (``maskattn.owner``'s rule)."""
    return owner_gone(read_owner(folder / _OWNER))
