"""The frames as SAM2 and SAM3 load them: a folder of ``00000.jpg``, ``00001.jpg``, … (their video loaders
read JPEG folders or MP4 files only, and order the files by the integer of their names).

Example::

    >>> import numpy as np, tempfile, pathlib, cv2
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> for i in range(2): _ = cv2.imwrite(str(d / f"frame_{i}.png"), np.full((4, 6, 3), 9, np.uint8))
    >>> src = video_frames(d)
    >>> out = pathlib.Path(tempfile.mkdtemp())
    >>> stage_jpegs(src, out); sorted(p.name for p in out.iterdir())
    ['00000.jpg', '00001.jpg']
"""

from __future__ import annotations

from pathlib import Path

import cv2

from maskattn.errors import MaskAttnError

__all__ = ["video_frames", "stage_jpegs"]


def video_frames(path):
    """A ``FrameSource`` whose frames are numbered 0, 1, … (what ``maskattn prior --frames`` pairs masks with)."""
    from maskattn.recon.plan.frames import FrameSource

    src = FrameSource(path)
    if src.numbers and src.numbers[0] != 0:
        raise MaskAttnError("--frames numbered from 0 (instance masks are written per frame from 00000)",
                            got=f"the first frame is number {src.numbers[0]} in {path}",
                            fix="renumber the frames from 0 (ffmpeg: -start_number 0)")
    src.check()
    return src


def stage_jpegs(src, folder, quality: int = 95) -> None:
    """Write every frame of ``src`` into ``folder`` as ``<index:05d>.jpg`` (RGB in, JPEG as the loaders expect)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(len(src)):
        bgr = cv2.cvtColor(src[i], cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(folder / f"{i:05d}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise MaskAttnError("a writable temporary folder for the JPEG frames", got=str(folder))
