"""Frames from a folder of images or a video file, read by index, as uint8 RGB (H, W, 3).

An image file is read as every family's own loader reads it — Pillow's ``Image.open(f).convert("RGB")``
(VGGT's ``load_and_preprocess_images``, π³'s ``load_images_as_tensor``, DA3's ``InputProcessor``,
MapAnything's ``load_images``) — where those loaders agree, and refused (``MaskAttnError``) where they
do not: an RGBA image with any transparent pixel (VGGT composites it on white, the others drop the
alpha) and a file with an EXIF orientation other than 1 (MapAnything's ``exif_transpose`` rotates it,
the other three do not). Flatten or rotate such frames once, the way you mean them, and pass those.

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

__all__ = ["FrameSource", "IMAGE_SUFFIXES", "read_image"]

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


_ORIENTATION = 0x0112  # the EXIF tag


def read_image(path) -> np.ndarray:
    """(H, W, 3) uint8: ``Image.open(path).convert("RGB")``, the upstream loaders' read, where they all agree (module docstring).

    Example::

        >>> import tempfile, pathlib
        >>> from PIL import Image
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "0.png"
        >>> Image.new("RGBA", (3, 2), (10, 20, 30, 128)).save(f)
        >>> read_image(f)
        Traceback (most recent call last):
        ...
        maskattn.errors.MaskAttnError: frames without transparent pixels (VGGT's loader composites them on white, π³'s, DA3's and MapAnything's drop the alpha); got 6 of 6 pixels with alpha < 255 in 0.png. Fix: flatten the frames first (e.g. Image.alpha_composite on the background you mean, then convert("RGB"))
    """
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            orientation = im.getexif().get(_ORIENTATION, 1)
            if orientation not in (None, 1):
                raise MaskAttnError("frames without an EXIF rotation (MapAnything's loader applies it, VGGT's, π³'s and "
                                    "DA3's do not: the families would see different images)",
                                    got=f"EXIF orientation {orientation} in {Path(path).name}",
                                    fix="rotate the frames once as you mean them (e.g. PIL.ImageOps.exif_transpose) and "
                                        "save them without the tag")
            if im.mode == "RGBA":
                alpha = np.asarray(im.getchannel("A"))
                if (alpha < 255).any():
                    raise MaskAttnError("frames without transparent pixels (VGGT's loader composites them on white, "
                                        "π³'s, DA3's and MapAnything's drop the alpha)",
                                        got=f"{int((alpha < 255).sum())} of {alpha.size} pixels with alpha < 255 in "
                                            f"{Path(path).name}",
                                        fix='flatten the frames first (e.g. Image.alpha_composite on the background '
                                            'you mean, then convert("RGB"))')
            return np.array(im.convert("RGB"))
    except MaskAttnError:
        raise
    except Exception as err:  # not an image Pillow can read
        raise MaskAttnError("a readable image", got=f"{path}: {type(err).__name__}: {err}") from err


class FrameSource:
    """Random access to the frames of a folder (ordered by frame number) or a video (``cv2.VideoCapture``).

    ``numbers``: the frame number of each index (the file names' numbers; 0..N-1 for a video); ``fps``: a video's
    frame rate as its container records it (None for a folder, or a video that records none).
    """

    fps = None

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
            if not self.path.is_file():  # a FIFO or a device would block OpenCV's open
                from maskattn.frameindex import _kind

                raise MaskAttnError("a frames folder or a video file", got=f"{self.path} is {_kind(self.path)}",
                                    fix="give the video file itself, or a folder of its frames")
            self.files = []
            self._video = cv2.VideoCapture(str(self.path))
            if not self._video.isOpened():
                raise MaskAttnError("a video OpenCV can read", got=str(self.path))
            self._count = int(self._video.get(cv2.CAP_PROP_FRAME_COUNT))
            rate = float(self._video.get(cv2.CAP_PROP_FPS) or 0.0)
            self.fps = rate if np.isfinite(rate) and 0 < rate < 1000 else None  # what the container says
            self.numbers = list(range(self._count))
            first = self[0]
        self.size = first.shape[:2]

    def __len__(self) -> int:
        return len(self.files) if self._video is None else self._count

    def __getitem__(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self):
            raise MaskAttnError(f"a frame index in 0..{len(self) - 1}", got=str(i))
        if self._video is None:
            img = read_image(self.files[i])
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
