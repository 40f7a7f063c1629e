"""A synthetic clip as the MP4 a user's camera gives, and the README's ffmpeg step where ffmpeg may be missing.

Used by ``tests/test_readme.py`` and ``benchmarks/bench_quickstart.py`` to run the quick start as written.

Example::

    >>> import tempfile, pathlib
    >>> from maskattn.cli.main import main
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> main(["synth", "--out", str(d / "clip"), "--num-frames", "3", "--size", "32", "40"])  # doctest: +ELLIPSIS
    wrote 3 frames ...
    0
    >>> _ = write_mp4(d / "clip" / "frames", d / "clip.mp4"); (d / "out").mkdir()
    >>> extract_frames(["ffmpeg", "-i", str(d / "clip.mp4"), "-start_number", "0", str(d / "out" / "%05d.jpg")])
    3
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from maskattn.errors import MaskAttnError

__all__ = ["write_mp4", "extract_frames"]


def write_mp4(frames_dir, path, fps: float = 30) -> Path:
    """The frames of ``frames_dir`` (numbered files, in their numeric order) as an MP4 at ``fps``."""
    import cv2

    files = sorted(Path(frames_dir).iterdir(), key=lambda p: int(re.findall(r"\d+", p.stem)[-1]))
    first = cv2.imread(str(files[0]))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    if not writer.isOpened():
        raise MaskAttnError("an MP4 writer (OpenCV with mp4v)", got="none opens here", fix="install opencv-python-headless")
    for f in files:
        writer.write(cv2.imread(str(f)))
    writer.release()
    return Path(path)


def extract_frames(cmd: list[str], cwd=None) -> int | None:
    """Run an ``ffmpeg -i VIDEO … PATTERN`` command as written where ffmpeg exists, else decode VIDEO with OpenCV
    into PATTERN (``%05d``-style, numbered from 0); returns the frames written (None when ffmpeg ran)."""
    cwd = Path(cwd or ".")
    if shutil.which("ffmpeg"):
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True)
        return None
    import cv2

    video, pattern, i = cv2.VideoCapture(str(cwd / cmd[cmd.index("-i") + 1])), str(cwd / cmd[-1]), 0
    while True:
        ok, frame = video.read()
        if not ok:
            return i
        if not cv2.imwrite(pattern % i, frame):
            raise MaskAttnError(f"a writable {Path(pattern % i).parent}", got=f"cannot write {pattern % i}",
                                fix="make the frames' folder first (mkdir -p)")
        i += 1
