"""The one rule that turns per-frame file names into frame indices (frames, masks, instance folders).

A per-frame file's index is the number its name ends in (``00042.png``, ``frame_42.jpg``, ``42.png``
are all frame 42; zero padding does not matter), and files are ordered by that number, never by name
(``10.png`` comes after ``9.png``). A name without a trailing number, or two files naming the same
number (``7.png`` and ``007.png``), is refused. ``contiguous`` additionally refuses gaps (a missing
frame would silently shift or empty every later one).

Example::

    >>> from pathlib import Path
    >>> [p.name for p, _ in numbered([Path("10.png"), Path("9.png"), Path("0.png")])]
    ['0.png', '9.png', '10.png']
    >>> contiguous(numbered([Path("0.png"), Path("2.png")]), "masks")
    Traceback (most recent call last):
    ...
    maskattn.errors.MaskAttnError: masks numbered without gaps; got frame 1 missing (numbers 0..2). Fix: ...
"""

from __future__ import annotations

import re
from pathlib import Path

from maskattn.errors import MaskAttnError

__all__ = ["frame_number", "numbered", "contiguous", "same_numbers"]

_TRAILING = re.compile(r"(\d+)$")


def frame_number(path) -> int:
    """The number a file's stem ends in: ``frame_0042.png`` → 42."""
    path = Path(path)
    m = _TRAILING.search(path.stem)
    if not m:
        raise MaskAttnError("file names that end in the frame number (e.g. 00042.png)", got=path.name,
                            fix="rename the files with their frame number (ffmpeg writes %05d.png)")
    return int(m.group(1))


def numbered(paths) -> list[tuple[Path, int]]:
    """``[(path, number)]`` sorted by number; duplicates (``7.png`` and ``007.png``) are refused, and so is an entry
    that is not a regular file (a FIFO, a socket, a device, a folder named like a frame: reading it would block or
    fail halfway through a run)."""
    paths = [Path(p) for p in paths]
    odd = [p for p in paths if (p.exists() or p.is_symlink()) and not p.is_file()]  # names alone are not read here
    if odd:
        raise MaskAttnError("per-frame files that are regular files",
                            got=f"{odd[0]} is {_kind(odd[0])}" + (f" (and {len(odd) - 1} more)" if len(odd) > 1 else ""),
                            fix="remove it from the folder, or replace it by the image file itself")
    pairs = sorted(((Path(p), frame_number(p)) for p in paths), key=lambda pn: (pn[1], pn[0].name))
    for (a, na), (b, nb) in zip(pairs, pairs[1:]):
        if na == nb:
            raise MaskAttnError("one file per frame number", got=f"{a.name} and {b.name} both name frame {na}",
                                fix="remove or rename one of them")
    return pairs


def _kind(p: Path) -> str:
    import stat

    try:
        mode = p.stat().st_mode
    except OSError:
        return "a broken link" if p.is_symlink() else "unreadable"
    return ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else
            "a folder" if stat.S_ISDIR(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else
            "not a regular file")


def contiguous(pairs, what: str, start: int | None = None) -> list[tuple[Path, int]]:
    """``pairs`` unchanged if their numbers run without gaps (from ``start`` when given)."""
    if not pairs:
        return pairs
    nums = [n for _, n in pairs]
    if start is not None and nums[0] != start:
        raise MaskAttnError(f"{what} numbered from {start}", got=f"the first is {pairs[0][0].name} (frame {nums[0]})",
                            fix=f"number the files from {start} (ffmpeg: -start_number {start})")
    for prev, cur in zip(nums, nums[1:]):
        if cur != prev + 1:
            missing = f"frame {prev + 1}" if cur == prev + 2 else f"frames {prev + 1}..{cur - 1}"
            raise MaskAttnError(f"{what} numbered without gaps", got=f"{missing} missing (numbers {nums[0]}..{nums[-1]})",
                                fix="restore the missing file(s); a missing frame would pair every later one wrongly")
    return pairs


def same_numbers(a: list[int], b: list[int], what_a: str, what_b: str) -> None:
    """Refuse two per-frame folders that name different frame numbers."""
    if list(a) == list(b):
        return
    if len(a) != len(b):
        got = f"{len(a)} {what_a} and {len(b)} {what_b}"
    else:
        k = next(i for i, (x, y) in enumerate(zip(a, b)) if x != y)
        got = f"{what_a} {a[0]}..{a[-1]} but {what_b} {b[0]}..{b[-1]} (first difference at position {k}: {a[k]} vs {b[k]})"
    raise MaskAttnError(f"{what_a} and {what_b} naming the same frame numbers", got=got,
                        fix="build the masks from the same frames (file numbers must agree: 00042.png ↔ 00042.png)")
