"""The fused static map: chunk points mapped by their Sim(3), filtered, voxel-averaged while streaming.

Points are accumulated chunk by chunk into a voxel grid (one averaged point and colour per occupied
voxel), so memory is bounded by the occupied volume, not by the number of frames — the paper's 40
chunks × 180 frames at 518×392 (1.5 G points) fit easily; with a ``spill_dir`` it is bounded by a fixed
budget whatever the map's size (the rest waits in sorted runs on disk, ``runs.py``). ``fuse_chunks``
does it for a list of chunk outputs; a streaming pipeline feeds a ``VoxelFusion`` one chunk at a time and
reads ``result()`` or, slab by slab, ``blocks()``:

    >>> import numpy as np
    >>> fusion = VoxelFusion(voxel=1.0)
    >>> fusion.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [5.0, 5.0, 5.0]]), np.zeros((3, 3), np.uint8))
    >>> cloud = fusion.result()
    >>> len(cloud), cloud.points().round(2).tolist()
    (2, [[0.15, 0.15, 0.15], [5.0, 5.0, 5.0]])

Exact by construction: a point's place inside its voxel is kept as an integer number of 2⁻³² voxel
(its coordinate rounded to that grid, the rounding that already decides its voxel) and every sum is an
integer sum, so the result does not depend on how the points are split into ``add`` calls, in what
order they come, or how they are grouped inside — feeding chunks one at a time gives the very bits that
``fuse_chunks`` gives on all of them.

Why one file: the in-memory grid, its spill to sorted runs and the slab-by-slab merge back share one
integer key and sum layout; the bit-identity of spilled and unspilled fusion rests on them being one code path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.recon.stitching.sim3 import apply_sim3
from maskattn.recon.fusion.runs import VoxelRuns

__all__ = ["FusedCloud", "VoxelFusion", "default_voxel", "fuse_chunks"]

_BITS = 21  # bits per axis of a packed voxel key: voxel indices within ±2**20 of the origin
_OFFSET = 1 << (_BITS - 1)
_FRAC = 32  # a point's place inside its voxel, in whole units of 2**-32 voxel (sums exact to 2**31 points a voxel)
_BIAS = float(1 << (_FRAC + _BITS - 1))  # added in float64: rounds to whole units, and makes every value positive
_TOP = float(1 << (_FRAC + _BITS))
_LOW = (1 << _FRAC) - 1
_AXIS = (1 << _BITS) - 1
_SUB = 1 << 15  # points reduced at once: their temporaries stay in the CPU's cache
_SLAB = 1 << 16  # voxel entries merged at once, for the same reason
_BUDGET = 1 << 22  # voxel entries that may wait beside the merged ones before they are merged
_MAX_BLOCKS = 1 << 10  # waiting blocks before a merge: bounds the merge's per-slab loop (and its sums' range)
_MAX_RUNS = 1 << 20  # spilled runs: one merge adds at most one entry per run to a voxel (fraction sums exact)
_OUT_SLAB = 1 << 19  # voxel entries merged and finalized at once when the map is read out


@dataclass(frozen=True, eq=False)
class FusedCloud:
    """One averaged point and colour per occupied voxel, voxels in the order of their (x, y, z) indices.

    ``points()`` (M, 3) float64, ``colors()`` (M, 3) uint8 (black where no colours were given), ``counts``
    (M,) how many points each voxel averaged, ``points_in`` every point fused, ``voxel`` the voxel size.
    """

    voxel: float
    points_in: int
    counts: np.ndarray
    _points: np.ndarray
    _colors: np.ndarray

    def __len__(self) -> int:
        return len(self.counts)

    def points(self) -> np.ndarray:
        return self._points

    def colors(self) -> np.ndarray:
        return self._colors


class VoxelFusion:
    """A streaming voxel accumulator: ``add`` one chunk's points at a time, then read ``result()``.

    ``voxel``: voxel size in the points' units; ``conf_quantile``: in each ``add``, drop the points whose
    confidence is below this quantile of that call's ``conf`` (so call ``add`` once per chunk, as
    ``fuse_chunks`` does); 0 keeps every point.

    Each call quantizes its points in batches of 32 k (their temporaries stay in the CPU's cache), sorts
    each batch once on voxel keys packed with the point's index into one int64, and sums per voxel.
    Those per-batch sums wait in one arena and are merged into the sorted merged voxels (in place, slab
    by slab of the key range) once they outnumber them, or 4 M entries: the work per point stays bounded
    and memory stays a small multiple of the occupied voxels (64 bytes each) plus the waiting entries.

    ``spill_dir``: a folder; then memory stays bounded whatever the map's size — once ``memory_voxels``
    merged voxels are held, they are written there as one sorted run (``VoxelRuns``, in a fresh
    sub-folder removed when this object goes) and memory starts afresh; ``blocks()`` merges the runs
    slab by slab of the key range, ``result()`` into one cloud. The sums are integers, so the result
    is the very bits of the in-memory one.
    """

    def __init__(self, voxel: float, *, conf_quantile: float = 0.0, spill_dir=None, memory_voxels: int = 1 << 20):
        if isinstance(voxel, bool) or not isinstance(voxel, (int, float, np.integer, np.floating)) or not voxel > 0 \
                or not np.isfinite(voxel):
            raise MaskAttnError("a positive voxel size (finite)", got=repr(voxel))
        if isinstance(conf_quantile, bool) or not isinstance(conf_quantile, (int, float, np.integer, np.floating)) \
                or not 0 <= conf_quantile < 1:
            raise MaskAttnError("conf_quantile in [0, 1): the share of each chunk's least confident points to drop",
                                got=repr(conf_quantile), fix="e.g. 0.1, or 0 to keep every point")
        if isinstance(memory_voxels, bool) or not isinstance(memory_voxels, (int, np.integer)) \
                or not memory_voxels >= _SUB:
            raise MaskAttnError(f"memory_voxels: an int ≥ {_SUB}, voxels held in memory before they are spilled",
                                got=repr(memory_voxels), fix="e.g. 1 << 20 (64 MB of sums)")
        self.voxel = float(voxel)
        self.conf_quantile = float(conf_quantile)
        self._spill_dir = None if spill_dir is None else VoxelRuns.check_folder(spill_dir)
        self._runs = None
        self._memory_voxels = int(memory_voxels)
        budget = _BUDGET if spill_dir is None else max(self._memory_voxels // 2, _SUB)
        self._budget = budget
        self._count: tuple[int, int] | None = None  # (points_in, voxels) of the last full read-out
        self._scale = (1.0 / self.voxel) * float(1 << _FRAC)  # exactly 2**32 × (1/voxel): the same voxels as p·(1/voxel)
        # merged voxels (sorted packed keys and their sums (7, M) int64); blocks reduced since, each sorted,
        # waiting in one arena; all in arrays that are reused, since fresh memory is slow to touch
        # capacities only reserve address space: pages are touched as entries are written
        self._store = _Table(2 * _BUDGET + _SUB if spill_dir is None else 2 * (self._memory_voxels + _SUB))
        self._arena = _Table(_BUDGET + _SUB if spill_dir is None else self._memory_voxels + 2 * _SUB)
        self._work, self._out = _Table(), _Table()
        self._blocks: list[int] = [0]  # where each waiting block starts in the arena
        self._buf = np.empty((3, _SUB))  # workspace, reused by every batch
        self._fixed = np.empty((3, _SUB), np.int64)
        self._frac = np.empty((3, _SUB), np.int64)
        self._key = np.empty(_SUB, np.int64)
        self._gid = np.empty(_SUB, np.intp)
        self._rg = np.empty(_SUB, np.int64)
        self._slots = self._slot_of = self._uniq = self._ksums = None  # the compiled kernel's workspace
        self._runs_seen = True  # the last batch had runs of points in one voxel (then the kernel pays)
        self._colored: bool | None = None
        self._result: FusedCloud | None = None  # the last result(), while no point came since
        self.points_in = 0

    def __len__(self) -> int:
        """Occupied voxels so far (with spilled runs: one pass over them, unless the map was just read out)."""
        self._merge()
        if self._runs is None:
            return self._store.n
        if self._count is None or self._count[0] != self.points_in:
            self._count = (self.points_in, sum(len(k) for k, _ in self._voxel_slabs()))
        return self._count[1]

    @property
    def spilled(self) -> int:
        """How many sorted runs went to ``spill_dir`` so far."""
        return 0 if self._runs is None else len(self._runs)

    @property
    def spilled_bytes(self) -> int:
        """Bytes those runs take on disk (64 per voxel entry)."""
        return 0 if self._runs is None else 64 * self._runs.entries()

    def blocks(self):
        """The fused cloud in voxel order, one slab at a time: yields (points (m, 3) float64, colours (m, 3)
        uint8, counts (m,)) — what ``result()`` holds, concatenated — in memory one slab at a time."""
        done = 0
        for keys, sums in self._voxel_slabs():
            done += len(keys)
            yield _finalize(keys, sums, self.voxel)
        self._count = (self.points_in, done)

    def close(self) -> None:
        """Remove the spilled runs now (``result()`` and ``blocks()`` need them: call this when done)."""
        if self._runs is not None:
            self._runs.close()

    def add(self, points, colors=None, conf=None, *, drop=None) -> None:
        """Fuse one chunk's points (N, 3) in the global frame.

        ``colors`` (N, 3) uint8 or None (then every call must omit them); ``conf`` (N,) the points'
        confidence, required when ``conf_quantile`` > 0: points below its quantile are dropped; ``drop``
        (N,) bool, points to leave out after the quantile is taken (the dynamic prior at their pixels).
        """
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise MaskAttnError("points of shape (N, 3)", got=f"shape {pts.shape}")
        if not (np.issubdtype(pts.dtype, np.floating) or np.issubdtype(pts.dtype, np.integer)):
            raise MaskAttnError("real point coordinates", got=f"dtype {pts.dtype}")
        n = len(pts)
        cols = self._check_colors(colors, n)
        keep = None
        if self.conf_quantile > 0:
            if conf is None:
                raise MaskAttnError(f"each point's confidence, to drop those below the {self.conf_quantile} quantile",
                                    got="conf=None", fix="pass conf=..., or build the VoxelFusion with conf_quantile=0")
            c = np.asarray(conf)
            if c.shape != (n,):
                raise MaskAttnError(f"conf of shape ({n},), one per point", got=f"shape {c.shape}")
            if n:
                keep = c >= np.quantile(c, self.conf_quantile)
        if drop is not None:
            d = np.asarray(drop)
            if d.shape != (n,) or d.dtype != bool:
                raise MaskAttnError(f"drop: a bool array of shape ({n},)", got=f"{d.dtype} of shape {d.shape}")
            keep = ~d if keep is None else keep & ~d
        if keep is not None:
            pts = pts[keep]
            cols = None if cols is None else cols[keep]
        self._add(pts, cols)

    def add_chunk(self, out, sim, dynamic=None) -> None:
        """Fuse one ``ChunkOutput``'s valid points mapped by ``sim`` = (s, R, t): exactly what ``fuse_chunks``
        does for each chunk. ``dynamic``: this chunk's own prior rows (S, H, W) bool, or None."""
        keep = out.valid()
        if self.conf_quantile > 0:
            keep &= out.conf >= np.quantile(out.conf[keep], self.conf_quantile) if keep.any() else keep
        if dynamic is not None:
            d = np.asarray(dynamic)
            if d.shape != keep.shape:
                raise MaskAttnError(f"the chunk's prior rows of shape {keep.shape}", got=f"shape {d.shape}",
                                    fix="pass prior[out.frames], the rows of this chunk's frames")
            keep &= ~_as_bool(d)
        points, rgb = out.points, out.rgb
        for f in range(len(keep)):  # frame by frame: float64 temporaries of one frame, not of the chunk
            pts = apply_sim3(sim, points[f][keep[f]].astype(float))
            self._add(pts, self._check_colors(None if rgb is None else rgb[f][keep[f]], len(pts)))

    def points(self) -> np.ndarray:
        """``result().points()``: kept for callers that read the accumulator itself."""
        return self.result().points()

    def colors(self) -> np.ndarray:
        """``result().colors()``."""
        return self.result().colors()

    @property
    def counts(self) -> np.ndarray:
        """``result().counts``: how many points each voxel averaged."""
        return self.result().counts

    def result(self) -> FusedCloud:
        """The fused cloud so far (adding more afterwards is fine)."""
        if self._result is not None and self._result.points_in == self.points_in:
            return self._result
        self._merge()
        if self._runs is None:
            n = self._store.n
            pts, cols, count = _finalize(self._store.keys[:n], self._store.sums[:, :n], self.voxel)
        else:
            parts = list(self.blocks()) or [(np.empty((0, 3)), np.empty((0, 3), np.uint8), np.empty(0, np.int64))]
            pts, cols, count = (np.concatenate([p[i] for p in parts]) for i in range(3))
        self._result = FusedCloud(self.voxel, self.points_in, count, pts, cols)
        return self._result

    # -- internals ---------------------------------------------------------------------------------------

    def _check_colors(self, colors, n):
        colored = colors is not None
        if self._colored is not None and colored != self._colored and n:
            raise MaskAttnError("colours in every add or in none (uncoloured points would average in as black)",
                                got="colours " + ("now, none before" if colored else "before, none now"))
        if not colored:
            if n:
                self._colored = False
            return None
        cols = np.asarray(colors)
        if cols.shape != (n, 3):
            raise MaskAttnError(f"colours of shape ({n}, 3)", got=f"shape {cols.shape}")
        if cols.dtype != np.uint8:
            if not np.issubdtype(cols.dtype, np.integer) or (n and (cols.min() < 0 or cols.max() > 255)):
                raise MaskAttnError("uint8 colours (0–255)", got=f"dtype {cols.dtype}", fix="pass rgb as uint8")
            cols = cols.astype(np.uint8)
        if n:
            self._colored = True
        return cols

    def _add(self, pts, cols) -> None:
        if not len(pts):
            return
        # refuse before anything is fused, so a refused add leaves no part of itself behind (the float ops
        # below are monotone: the extremes of the points are the extremes of their quantized values)
        # (every axis has the same limits: the extremes over all coordinates will do, and reduce fastest)
        lo = np.multiply(pts.min(), self._scale, dtype=np.float64) + _BIAS
        hi = np.multiply(pts.max(), self._scale, dtype=np.float64) + _BIAS
        if not (lo >= 0 and hi < _TOP):  # NaN fails both comparisons
            self._refuse(pts)
        k = 0
        while k < len(pts):
            kernel = _compiled_kernel() if self._runs_seen else None
            if kernel is not None:  # as many points as give at most _SUB voxels (a depth map: ~10 times that)
                keys, sums, used = self._reduce_compiled(kernel, pts[k:k + _KERNEL_SPAN],
                                                         None if cols is None else cols[k:k + _KERNEL_SPAN])
            else:
                (keys, sums), used = self._reduce(pts[k:k + _SUB], None if cols is None else cols[k:k + _SUB]), _SUB
            k += used
            self._arena.append(keys, sums)
            self._blocks.append(self._arena.n)
            # merge once the waiting entries outnumber the merged ones (or the budget): each merge then costs
            # about what its new entries bring, and with a spill folder both stay below memory_voxels
            if self._arena.n > max(self._store.n, self._budget) or len(self._blocks) > _MAX_BLOCKS:
                self._merge()
                if self._spill_dir is not None and self._store.n >= self._memory_voxels:
                    self._spill()
        self.points_in += len(pts)

    def _refuse(self, pts):
        if not np.isfinite(pts).all():
            raise MaskAttnError("finite points to fuse", got="NaN or inf coordinates")
        raise MaskAttnError(f"points within ±{_OFFSET * self.voxel:.3g} of the origin at voxel {self.voxel}",
                            got="points outside that range", fix="use a larger voxel or drop far outliers")

    def _reduce(self, pts, cols):
        """Up to ``_SUB`` points → (sorted unique packed keys (u,), sums (7, u) int64: fractions x y z, colours, count)."""
        m = len(pts)
        buf = self._buf[:, :m]
        np.multiply(pts.T, self._scale, out=buf, dtype=np.float64)
        buf += _BIAS
        lo, hi = buf.min(axis=1), buf.max(axis=1)
        if not ((lo >= 0).all() and (hi < _TOP).all()):  # checked in _add already: a safety net
            self._refuse(pts)
        fixed = self._fixed[:, :m]
        np.copyto(fixed, buf, casting="unsafe")  # exact: whole numbers below 2**53
        frac = self._frac[:, :m]
        np.bitwise_and(fixed, _LOW, out=frac)
        fixed >>= _FRAC
        qlo = lo.astype(np.int64) >> _FRAC
        fixed -= qlo[:, None]
        span = (hi.astype(np.int64) >> _FRAC) - qlo
        key, shifts = _pack(fixed, span, self._key[:m])
        key_bits = sum(shifts) + _bits(span[0])
        # each point's voxel number, for bincount: float64 sums of whole numbers below 2**53 are exact
        # (a batch sums at most 2**15 fractions below 2**32 each, and colours r + g·2**24 below 2**32)
        gid = self._gid[:m]
        change = key[1:] != key[:-1]
        heads = np.flatnonzero(np.concatenate(([True], change)))
        self._runs_seen = len(heads) < 0.8 * m
        if self._runs_seen:  # runs of points in one voxel (a depth map's neighbouring pixels): sort runs only
            run_key = key[heads]
            order, starts = _sort_groups(run_key, key_bits)
            u = len(starts)
            of_run = np.empty(len(run_key), np.intp)
            of_run[order] = np.repeat(_index(u), np.diff(np.append(starts, len(run_key))))
            gid[0] = of_run[0]
            np.take(of_run, np.cumsum(change), out=gid[1:])
            unique = run_key[order[starts]]
            counts = np.bincount(gid, None, u)
        else:
            order, starts = _sort_groups(key, key_bits)
            u = len(starts)
            counts = np.diff(np.append(starts, m))
            gid[order] = np.repeat(_index(u), counts)
            unique = key[order[starts]]
        sums = np.empty((7, u), np.int64)
        for i in range(3):
            sums[i] = np.bincount(gid, frac[i], u)
        if cols is not None:
            rg = self._rg[:m]
            np.left_shift(cols[:, 1], 24, out=rg, dtype=np.int64)
            rg |= cols[:, 0]
            packed = np.bincount(gid, rg, u).astype(np.int64)
            sums[3] = packed & ((1 << 24) - 1)
            sums[4] = packed >> 24
            sums[5] = np.bincount(gid, cols[:, 2], u)
        else:
            sums[3:6] = 0
        sums[6] = counts
        return _global_keys(unique, shifts, qlo), sums

    def _reduce_compiled(self, kernel, pts, cols):
        """``_reduce`` by the numba kernel ``_batch_sums`` (the same quantization, keys and integer sums) on the
        first points of ``pts`` that fall into at most ``_SUB`` voxels → (keys, sums, how many points it took)."""
        if self._slots is None:
            size = 1 << (2 * _SUB - 1).bit_length()  # a power of two ≥ 2 × the voxels a batch may hold
            self._slots, self._slot_of = np.full(size, -1, np.int64), np.empty(_SUB, np.int64)
            self._uniq, self._ksums = np.empty(_SUB, np.int64), np.empty((7, _SUB), np.int64)
        u, used = kernel(pts, self._scale, np.zeros((0, 3), np.uint8) if cols is None else cols, cols is not None,
                         self._slots, self._slot_of, self._uniq, self._ksums)
        if u < 0:  # checked in _add already: a safety net
            self._refuse(pts)
        # the kernel pays where neighbours share voxels; on points in random order numpy's integer sort and
        # bincount are quicker: the next batch takes that path (which says when runs come back)
        self._runs_seen = u < 0.8 * used
        keys = self._uniq[:u]
        order, _ = _sort_groups(*_compact(keys))  # each key once: the sorting permutation (an integer sort)
        return keys[order], np.take(self._ksums[:, :u], order, axis=1), used

    def _spill(self) -> None:
        """Write the merged voxels as one sorted run and start afresh in memory."""
        if self._runs is None:
            self._runs = VoxelRuns(self._spill_dir)
        if len(self._runs) >= _MAX_RUNS:
            raise MaskAttnError(f"at most {_MAX_RUNS} spilled runs", got=f"{len(self._runs)}",
                                fix="raise memory_voxels")
        n = self._store.n
        self._runs.write(self._store.keys[:n], self._store.sums[:, :n])
        self._store.n = 0

    def _voxel_slabs(self):
        """(keys, sums) of the merged map, slab by slab of the key range (views into reused buffers: each is
        valid until the next is asked for)."""
        self._merge()
        if self._runs is None:
            n = self._store.n
            for a in range(0, n, _OUT_SLAB):
                b = min(a + _OUT_SLAB, n)
                yield self._store.keys[a:b], self._store.sums[:, a:b]
            return
        if self._store.n:
            self._spill()  # every voxel in a run: one merge reads them all alike
        out = self._out
        big = self.points_in >= 1 << (63 - _FRAC)
        for parts in self._runs.slabs(_OUT_SLAB):
            if len(parts) == 1:
                keys, sums = parts[0]
            else:
                out.reserve(sum(len(k) for k, _ in parts))
                u = _combine(parts, self._work, out.keys, out.sums)
                keys, sums = out.keys[:u], out.sums[:, :u]
            if big and sums[6].max() >= 1 << (63 - _FRAC):
                raise MaskAttnError(f"fewer than 2**{63 - _FRAC} points in any one voxel (its int64 sums would overflow)",
                                    got=f"{sums[6].max()}", fix="use a smaller voxel")
            yield keys, sums

    def _merge(self) -> None:
        """Merge the waiting blocks into the merged voxels, in place, slab by slab of the key range.

        Fresh memory is slow to touch, so the merged voxels keep one buffer: slab j's result is written at
        its store start plus the waiting entries of the slabs before it (never past what slab j + 1 read
        from), last slab first, then the gaps are closed."""
        if self._arena.n == 0:
            return
        store, arena, ws = self._store, self._arena, self._work
        old = store.n
        store.reserve(old + arena.n)
        blocks = [(store.keys[:old], store.sums[:, :old])] if old else []
        blocks += [(arena.keys[a:b], arena.sums[:, a:b]) for a, b in zip(self._blocks[:-1], self._blocks[1:])]
        total = old + arena.n
        nslab = -(-total // _SLAB)
        if nslab > 1:  # slab edges from a sample of every block's keys
            step = max(1, total // (16 * nslab))
            sample = np.sort(np.concatenate([k[::step] for k, _ in blocks]))
            edges = sample[(np.arange(1, nslab) * len(sample)) // nslab]
            cuts = [np.concatenate(([0], np.searchsorted(k, edges), [len(k)])) for k, _ in blocks]
        else:
            cuts = [np.array([0, len(k)]) for k, _ in blocks]
        cuts = np.stack(cuts)  # (blocks, nslab + 1)
        sizes = np.diff(cuts, axis=1)
        # where slab j may write: its store entries' start plus every waiting entry of the slabs before it
        at = np.concatenate(([0], np.cumsum(sizes.sum(0))[:-1]))
        wrote = np.zeros(nslab, np.int64)
        for j in range(nslab - 1, -1, -1):
            parts = [(k[c[j]:c[j + 1]], s[:, c[j]:c[j + 1]]) for (k, s), c in zip(blocks, cuts) if c[j + 1] > c[j]]
            if not parts:
                continue
            p = at[j]
            if len(parts) == 1:
                keys, sums = parts[0]
                u = len(keys)
                store.keys[p:p + u] = keys
                store.sums[:, p:p + u] = sums
                wrote[j] = u
                continue
            wrote[j] = _combine(parts, ws, store.keys[p:], store.sums[:, p:])
        pos = 0
        for j in range(nslab):  # close the gaps, front to back (each move goes left)
            u = int(wrote[j])
            if u and at[j] != pos:
                store.keys[pos:pos + u] = store.keys[at[j]:at[j] + u]
                store.sums[:, pos:pos + u] = store.sums[:, at[j]:at[j] + u]
            pos += u
        store.n = pos
        arena.n, self._blocks = 0, [0]
        if self.points_in >= 1 << (63 - _FRAC) and store.sums[6, :pos].max() >= 1 << (63 - _FRAC):
            raise MaskAttnError(f"fewer than 2**{63 - _FRAC} points in any one voxel (its int64 sums would overflow)",
                                got=f"{store.sums[6, :pos].max()}", fix="use a smaller voxel")


def _combine(parts, ws, keys_out, sums_out) -> int:
    """Sorted blocks [(keys (m,), sums (7, m))], each key once per block → their union, sums added, written at
    the front of ``keys_out`` / ``sums_out`` (which may overlap the blocks: these are copied into the
    workspace ``ws`` first). Returns how many voxels were written."""
    n = sum(len(k) for k, _ in parts)
    ws.reserve(n)
    keys, sums, gid = ws.keys[:n], ws.sums[:, :n], ws.row[:n]
    np.concatenate([k for k, _ in parts], out=keys)
    np.concatenate([s for _, s in parts], axis=1, out=sums)
    order, starts = _sort_groups(*_compact(keys))
    u = len(starts)
    np.take(keys, order[starts], out=keys_out[:u])
    gid[order] = np.repeat(_index(u), np.diff(np.append(starts, n)))
    # bincount sums in float64, exact below 2**53: a voxel's colour sums and count stay below 255 · 2**31
    # (checked in _merge); its fraction sums go in two halves, each group having at most one entry per block
    # (at most _MAX_BLOCKS + 1 in a merge, _MAX_RUNS in a read-out: a low half sums below 2**53, a high half to
    # at most the count)
    for i in range(3):
        lo_sum = np.bincount(gid, sums[i] & _LOW, u)
        hi_sum = np.bincount(gid, sums[i] >> _FRAC, u)
        out = sums_out[i, :u]
        np.copyto(out, hi_sum, casting="unsafe")
        out <<= _FRAC
        out += lo_sum.astype(np.int64)
    for i in range(3, 7):
        np.copyto(sums_out[i, :u], np.bincount(gid, sums[i], u), casting="unsafe")
    return u


def _finalize(keys, sums, voxel):
    """Merged voxels → (points (u, 3) float64, colours (u, 3) uint8, counts (u,)): point = (voxel index + mean
    fraction) · voxel, colour = the rounded mean. Element by element, in pieces whose temporaries stay in
    the CPU's cache."""
    n = len(keys)
    count = sums[6]
    pts, cols = np.empty((n, 3)), np.empty((n, 3), np.uint8)
    q, tmp = np.empty(min(n, _SUB), np.int64), np.empty(min(n, _SUB))
    for a in range(0, n, _SUB):
        b = min(a + _SUB, n)
        qq, tt, c, k = q[:b - a], tmp[:b - a], count[a:b], keys[a:b]
        for i in range(3):
            np.right_shift(k, (2 - i) * _BITS, out=qq)
            qq &= _AXIS
            qq -= _OFFSET
            np.divide(sums[i, a:b], c, out=tt)
            tt /= float(1 << _FRAC)
            tt += qq
            tt *= voxel
            pts[a:b, i] = tt
            np.divide(sums[3 + i, a:b], c, out=tt)
            np.round(tt, out=tt)
            np.clip(tt, 0, 255, out=tt)
            cols[a:b, i] = tt
    return pts, cols, count.copy()


class _Table:
    """Voxel keys (n,) and their sums (7, n) int64, in arrays that grow by doubling and are reused."""

    def __init__(self, capacity: int = 0):  # np.empty only reserves: untouched pages cost nothing
        self.keys, self.sums, self.n = np.empty(capacity, np.int64), np.empty((7, capacity), np.int64), 0
        self.row = np.empty(capacity, np.int64)  # scratch, for the merge's workspace

    def reserve(self, n):
        if n > len(self.keys):
            cap = max(n, 2 * len(self.keys), 1 << 12)
            keys, sums = np.empty(cap, np.int64), np.empty((7, cap), np.int64)
            keys[:self.n], sums[:, :self.n] = self.keys[:self.n], self.sums[:, :self.n]
            self.keys, self.sums, self.row = keys, sums, np.empty(cap, np.int64)

    def append(self, keys, sums):
        u = len(keys)
        self.reserve(self.n + u)
        self.keys[self.n:self.n + u], self.sums[:, self.n:self.n + u] = keys, sums
        self.n += u


_INDEX = np.arange(max(_SUB, _SLAB) * 2, dtype=np.int64)


def _index(n):
    return _INDEX[:n] if n <= len(_INDEX) else np.arange(n, dtype=np.int64)


def _bits(span) -> int:
    return int(span).bit_length()


def _pack(q, span, out):
    """(3, n) non-negative voxel indices → (n,) int64 keys in (x, y, z) order, packed as tightly as ``span`` allows."""
    by, bz = _bits(span[1]), _bits(span[2])
    np.left_shift(q[0], by + bz, out=out)
    out |= q[1] << bz
    out |= q[2]
    return out, (by, bz)


def _compact(keys):
    """Packed keys → order-preserving keys as narrow as the slab allows, and their width in bits."""
    local = keys - keys.min()
    bits = _bits(local.max())
    if bits + _bits(len(keys)) <= 63:
        return local, bits
    q = np.stack([keys >> (2 * _BITS), (keys >> _BITS) & _AXIS, keys & _AXIS])
    lo = q.min(axis=1)
    q -= lo[:, None]
    span = q.max(axis=1)
    key, (by, bz) = _pack(q, span, np.empty(len(keys), np.int64))
    return key, by + bz + _bits(span[0])


def _global_keys(key, shifts, lo):
    by, bz = shifts
    x = (key >> (by + bz)) + lo[0]
    y = ((key >> bz) & ((1 << by) - 1)) + lo[1]
    z = (key & ((1 << bz) - 1)) + lo[2]
    x <<= 2 * _BITS
    y <<= _BITS
    x |= y
    x |= z
    return x


def _sort_groups(key, key_bits):
    """The permutation that sorts ``key`` and where each run of equal keys starts in it.

    Keys and indices share one int64 where they fit (``np.sort`` of plain integers is far quicker than
    ``argsort``); otherwise a stable argsort."""
    n = len(key)
    ib = max(int(n - 1).bit_length(), 1)
    if key_bits + ib <= 63:
        c = key << ib
        c |= _index(n)
        c.sort()
        order = c & ((1 << ib) - 1)
        c >>= ib
        sk = c
    else:
        order = np.argsort(key, kind="stable")
        sk = key[order]
    starts = np.flatnonzero(np.concatenate(([True], sk[1:] != sk[:-1])))
    return order, starts


_KERNEL_SPAN = 1 << 20  # points the compiled kernel may take in one batch (its voxels: at most _SUB)
_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 - 2**64, as an int64 (numba would widen the unsigned one to float)
_KERNEL = {}  # "fn": the compiled per-batch sums, None where numba is missing or MASKATTN_FUSION_KERNEL=numpy


def _compiled_kernel():
    """The numba kernel ``_batch_sums`` (compiled once, cached on disk), or None: then numpy does it.

    Both give the same integers (sums of integers, in any order, are exact), so the choice never changes a bit
    (tests/test_fusion_kernel.py). ``MASKATTN_FUSION_KERNEL=numpy`` turns the kernel off."""
    if "fn" not in _KERNEL:
        import os
        fn = None
        if os.environ.get("MASKATTN_FUSION_KERNEL", "") != "numpy":
            try:
                import numba
            except ImportError:
                numba = None
            if numba is not None:
                fn = numba.njit(cache=True, nogil=True)(_batch_sums)
        _KERNEL["fn"] = fn
    return _KERNEL["fn"]


def _batch_sums(pts, scale, rgb, colored, slots, slot_of, uniq, sums):  # pragma: no cover (runs compiled)
    """``VoxelFusion._reduce`` in one compiled pass: each point's fixed-point coordinates p·scale + bias (the very
    float64 operations numpy does), its voxel and fraction, its global key (as ``_global_keys`` makes it), then
    per-voxel integer sums by an open-addressing hash (consecutive points in one voxel, a depth map's
    neighbours, skip the look-up), up to the point that would make a voxel more than ``uniq`` holds. Writes the
    distinct keys to ``uniq[:u]`` (first-seen order) and their sums (fractions x y z, colours r g b, count) to
    ``sums[:, :u]``; returns (u, points taken), u = -1 where a point lies outside the range. ``slots`` (a power of
    two ≥ 2 × ``uniq``'s entries, all -1) is left all -1 again."""
    m = pts.shape[0]
    mask = slots.shape[0] - 1
    cap = uniq.shape[0]
    u = 0
    g = 0
    prev = -1
    for i in range(m):
        v0 = pts[i, 0] * scale + _BIAS
        v1 = pts[i, 1] * scale + _BIAS
        v2 = pts[i, 2] * scale + _BIAS
        if not (v0 >= 0.0 and v0 < _TOP and v1 >= 0.0 and v1 < _TOP and v2 >= 0.0 and v2 < _TOP):  # NaN fails
            for j in range(u):
                slots[slot_of[j]] = -1
            return -1, i
        x0, x1, x2 = np.int64(v0), np.int64(v1), np.int64(v2)  # exact: whole numbers below 2**53
        k = ((x0 >> _FRAC) << (2 * _BITS)) | ((x1 >> _FRAC) << _BITS) | (x2 >> _FRAC)
        if k != prev:  # keys are ≥ 0
            h = ((k * _GOLDEN) >> 40) & mask  # a Fibonacci hash (the int64 product wraps around)
            while True:
                sl = slots[h]
                if sl < 0:
                    if u == cap:  # full: the batch ends before this point
                        for j in range(u):
                            slots[slot_of[j]] = -1
                        return u, i
                    slots[h] = u
                    slot_of[u] = h
                    uniq[u] = k
                    for j in range(7):
                        sums[j, u] = 0
                    g = u
                    u += 1
                    break
                if uniq[sl] == k:
                    g = sl
                    break
                h = (h + 1) & mask
            prev = k
        sums[0, g] += x0 & _LOW
        sums[1, g] += x1 & _LOW
        sums[2, g] += x2 & _LOW
        if colored:
            sums[3, g] += rgb[i, 0]
            sums[4, g] += rgb[i, 1]
            sums[5, g] += rgb[i, 2]
        sums[6, g] += 1
    for j in range(u):
        slots[slot_of[j]] = -1
    return u, m


def _as_bool(mask):
    if mask.dtype == bool:
        return mask
    if np.issubdtype(mask.dtype, np.integer) and mask.size and (mask.min() < 0 or mask.max() > 1):
        raise MaskAttnError("a bool dynamic prior (or 0/1)", got=f"{mask.dtype} values {mask.min()}…{mask.max()}")
    if not np.issubdtype(mask.dtype, np.integer) and mask.dtype != bool:
        raise MaskAttnError("a bool dynamic prior", got=f"dtype {mask.dtype}")
    return mask.astype(bool)


def default_voxel(first) -> float:
    """``fuse_chunks``' default voxel size: 1/200 of the first chunk's median valid depth."""
    valid = first.valid()
    if not valid.any():
        raise MaskAttnError("a first chunk with some valid depth, to size the voxels", got="no valid depth",
                            fix="pass voxel=... explicitly")
    return float(np.median(first.depth[valid])) / 200.0


def fuse_chunks(outputs, sims, *, voxel: float | None = None, conf_quantile: float = 0.1, dynamic=None,
                progress=None) -> FusedCloud:
    """Fuse every chunk's confident points in the global frame.

    ``voxel``: voxel size in global units (default ``default_voxel(outputs[0])``: 1/200 of the first
    chunk's median depth); ``conf_quantile``: drop each chunk's least confident valid points below this
    quantile; ``dynamic``: an optional prior (N, H, W) over the whole video — points on pixels it marks
    are dropped. The same as ``VoxelFusion.add_chunk`` on each chunk in turn.
    """
    if len(outputs) != len(sims):
        raise MaskAttnError("one Sim(3) per chunk", got=f"{len(sims)} for {len(outputs)} chunks")
    if voxel is None:
        if not len(outputs):
            raise MaskAttnError("at least one chunk to size the voxels from", got="none", fix="pass voxel=...")
        voxel = default_voxel(outputs[0])
    fusion = VoxelFusion(voxel, conf_quantile=conf_quantile)
    prior = None if dynamic is None else np.asarray(dynamic)
    items = list(zip(outputs, sims))
    for out, sim in (items if progress is None else progress(items)):
        fusion.add_chunk(out, sim, None if prior is None else prior[out.frames])
    return fusion.result()
