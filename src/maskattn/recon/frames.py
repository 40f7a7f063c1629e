"""Frames from a folder of images or a video file, read by index, as uint8 RGB (H, W, 3).

A folder's frames are ordered by the number their names end in (``maskattn.frameindex``: ``0.png``,
``1.png`` … ``10.png`` in that order), must be numbered without gaps, and keep those numbers in
``numbers`` so masks can be checked to name the same frames.

Example::

    >>> import numpy as np, tempfile, pathlib, cv2
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> for i in range(3): _ = cv2.imwrite(str(d / f"{i:05d}.png"), np.full((4, 6, 3), i, np.uint8))
    >>> src = FrameSource(d)
    >>> len(src), src.size, int(src[2][0, 0, 0])
    (3, (4, 6), 2)
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from maskattn.errors import MaskAttnError
from maskattn.frameindex import contiguous, numbered

__all__ = ["FrameSource", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def header_sizes(files, what: str = "a readable image"):
    """(index, path, (H, W)) of each image file from its header alone (Pillow), unreadable ones refused."""
    from PIL import Image

    for i, f in enumerate(files):
        try:
            with Image.open(f) as im:
                size = (im.height, im.width)
        except Exception as err:
            raise MaskAttnError(what, got=f"{f}: {err}") from err
        yield i, f, size


class FrameSource:
    """Random access to the frames of a folder (ordered by frame number) or a video (``cv2.VideoCapture``).

    ``numbers``: the frame number of each index (the file names' numbers; 0..N-1 for a video).
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise MaskAttnError("an existing frames folder or video file", got=str(self.path))
        if self.path.is_dir():
            images = [p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
            if not images:
                raise MaskAttnError(f"images ({', '.join(IMAGE_SUFFIXES)}) in the frames folder", got=f"none in {self.path}")
            pairs = contiguous(numbered(images), f"frames in {self.path}")
            self.files = [f for f, _ in pairs]
            self.numbers = [n for _, n in pairs]
            self._video = None
            first = self[0]
        else:
            self.files = []
            self._video = cv2.VideoCapture(str(self.path))
            if not self._video.isOpened():
                raise MaskAttnError("a video OpenCV can read", got=str(self.path))
            self._count = int(self._video.get(cv2.CAP_PROP_FRAME_COUNT))
            self.numbers = list(range(self._count))
            first = self[0]
        self.size = first.shape[:2]

    def __len__(self) -> int:
        return len(self.files) if self._video is None else self._count

    def __getitem__(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self):
            raise MaskAttnError(f"a frame index in 0..{len(self) - 1}", got=str(i))
        if self._video is None:
            img = cv2.imread(str(self.files[i]), cv2.IMREAD_COLOR)
            if img is None:
                raise MaskAttnError("a readable image", got=str(self.files[i]))
        else:
            self._video.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, img = self._video.read()
            if not ok:
                raise MaskAttnError(f"frame {i} of the video", got=f"no frame from {self.path}")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if hasattr(self, "size") and img.shape[:2] != self.size:
            raise MaskAttnError(f"every frame of size {self.size}", got=f"{img.shape[:2]} at frame {i}")
        return img

    def check(self) -> None:
        """Refuse, before any work, a folder whose images are not all of the first frame's size (headers only)."""
        if self._video is not None:
            return
        try:
            import PIL  # noqa: F401
        except ImportError:  # pragma: no cover - without Pillow each frame is still checked when read
            return
        for i, f, size in header_sizes(self.files):
            if size != tuple(self.size):
                raise MaskAttnError(f"every frame of size {self.size}", got=f"{size} at frame {i} ({f.name})",
                                    fix="resize all frames to one resolution (chunks are stitched at one resolution)")

    def stack(self, indices) -> np.ndarray:
        """(S, H, W, 3) uint8 for the given frame indices."""
        return np.stack([self[int(i)] for i in indices])
