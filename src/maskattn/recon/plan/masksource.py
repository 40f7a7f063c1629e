"""The prior, read frame by frame: a folder of 0/255 PNGs or a safetensors stack, never the whole video at once.

``MaskSource`` indexes like the (T, H, W) bool array ``maskattn.prior.io.read_prior_pngs`` /
``read_prior_safetensors`` would return — an int gives one (H, W) mask, an index array or a slice a
stack — and decodes exactly as they do, so a chunk's mask slice (and its provenance digest) is the same,
but memory holds only the frames asked for.

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> from maskattn.prior.io import write_prior_pngs, read_prior_pngs
    >>> d = pathlib.Path(tempfile.mkdtemp()) / "prior"
    >>> m = np.zeros((5, 4, 6), bool); m[2, 1:3, 2:4] = True
    >>> write_prior_pngs(m, d)
    >>> src = MaskSource(d)
    >>> len(src), src.size, bool(np.array_equal(src[np.array([1, 2])], read_prior_pngs(d)[[1, 2]]))
    (5, (4, 6), True)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maskattn.errors import MaskAttnError

__all__ = ["MaskSource"]


class MaskSource:
    """Lazy per-frame access to a prior: a folder of binary mask PNGs (``numbers``: the frame numbers their
    names give) or a ``.safetensors`` stack (``key``, default ``"dynamic"``; ``numbers`` None)."""

    def __init__(self, path, key: str = "dynamic"):
        self.path, self.key = Path(path), key
        if not self.path.exists():
            raise MaskAttnError("a folder of mask PNGs or a .safetensors stack", got=f"{self.path} does not exist")
        if self.path.suffix == ".safetensors":
            from safetensors import safe_open

            try:
                with safe_open(str(self.path), framework="numpy") as f:
                    shape = f.get_slice(key).get_shape()
            except Exception as err:
                raise MaskAttnError(f"a safetensors file with a {key!r} array", got=f"{self.path}: {err}") from err
            if len(shape) != 3:
                raise MaskAttnError(f"a (T, H, W) {key!r} stack", got=f"shape {tuple(shape)} in {self.path}")
            self.files, self.numbers, self._len = None, None, int(shape[0])
            self.size = (int(shape[1]), int(shape[2]))
        else:
            from maskattn.prior.io import prior_png_numbers

            pairs = prior_png_numbers(self.path, paths=True)
            if not pairs:
                raise MaskAttnError("a folder of binary mask PNGs", got=f"none in {self.path}")
            self.files = [f for f, _ in pairs]
            self.numbers = [n for _, n in pairs]
            self._len = len(self.files)
            self.size = self._png(0).shape

    def __len__(self) -> int:
        return self._len

    @property
    def shape(self) -> tuple:
        return (self._len, *self.size)

    def _png(self, i: int) -> np.ndarray:
        from maskattn.prior.io import _binary_png

        m = _binary_png(self.files[i])
        if hasattr(self, "size") and m.shape != tuple(self.size):
            raise MaskAttnError("mask PNGs of one size", got=f"{m.shape} at {self.files[i].name}, {self.size} at the first")
        return m

    def _frame(self, i: int) -> np.ndarray:
        if not 0 <= i < self._len:
            raise MaskAttnError(f"a mask index in 0..{self._len - 1}", got=str(i))
        return self._png(i) if self.files is not None else self._rows(np.array([i]))[0]

    def _rows(self, idx: np.ndarray) -> np.ndarray:
        if self.files is not None:
            return np.stack([self._frame(int(i)) for i in idx]) if len(idx) else np.zeros((0, *self.size), bool)
        from safetensors import safe_open

        if len(idx) == 0:
            return np.zeros((0, *self.size), bool)
        if idx.min() < 0 or idx.max() >= self._len:
            raise MaskAttnError(f"mask indices in 0..{self._len - 1}", got=f"{int(idx.min())}..{int(idx.max())}")
        lo, hi = int(idx.min()), int(idx.max()) + 1
        with safe_open(str(self.path), framework="numpy") as f:
            return f.get_slice(self.key)[lo:hi][idx - lo].astype(bool)

    def __getitem__(self, i):
        if isinstance(i, (int, np.integer)):
            return self._frame(int(i))
        if isinstance(i, slice):
            return self._rows(np.arange(self._len)[i])
        return self._rows(np.asarray(i, np.int64).reshape(-1))

    def __array__(self, dtype=None, copy=None):
        raise MaskAttnError("a prior read frame by frame (index it, e.g. masks[frames])",
                            got="a request for the whole video's masks at once",
                            fix="index the MaskSource with the frames you need")

    def check(self) -> None:
        """Refuse, before any work, PNGs not all of the first one's size (headers only)."""
        if self.files is None:
            return
        from maskattn.recon.plan.frames import header_sizes

        for _, f, size in header_sizes(self.files, "a readable PNG"):
            if size != tuple(self.size):
                raise MaskAttnError("mask PNGs of one size", got=f"{size} at {f.name}, {self.size} at the first")
