"""When each object is dynamic: onsets and interaction windows, per mode (cumulative, dynamic-only, all, hands).

An object's manipulation is given either as one onset frame ``a_i`` or as inclusive windows
``[(start, end), …]``. ``cumulative`` (the paper's A4) keeps an object active from its onset to the end
of the video, so a moved object can never re-enter the static map; ``dynamic`` only while it is inside
a window; ``all`` at every frame (the paper's overall-mask ablation); ``hands`` never.

Example::

    >>> w = normalise_onsets({3: 5, 4: [(2, 3), (8, 9)]})
    >>> [active(w, 4, t, "dynamic") for t in (1, 2, 5, 9)], active(w, 3, 7, "cumulative")
    ([False, True, False, True], True)
"""

from __future__ import annotations

from maskattn.errors import MaskAttnError

__all__ = ["MODES", "normalise_onsets", "active"]

MODES = ("cumulative", "dynamic", "all", "hands")


def normalise_onsets(onsets) -> dict[int, list[tuple[int, int | None]]]:
    """{track: int | [(start, end), …]} → {track: sorted windows}; an int onset becomes [(a, None)]."""
    out = {}
    for tid, value in dict(onsets).items():
        try:
            tid = int(tid)
        except (TypeError, ValueError):
            raise MaskAttnError("integer track ids as onset keys", got=repr(tid)) from None
        if isinstance(value, bool):
            raise MaskAttnError(f"an onset frame or windows for track {tid}", got=repr(value))
        if isinstance(value, (int,)) or (hasattr(value, "__int__") and not hasattr(value, "__len__")):
            if int(value) < 0:
                raise MaskAttnError(f"a non-negative onset for track {tid}", got=str(value))
            out[tid] = [(int(value), None)]
            continue
        windows = []
        for w in value:
            if len(w) != 2 or int(w[0]) < 0 or int(w[1]) < int(w[0]):
                raise MaskAttnError(f"windows (start, end) with 0 <= start <= end for track {tid}", got=repr(w))
            windows.append((int(w[0]), int(w[1])))
        if not windows:
            raise MaskAttnError(f"at least one window for track {tid}", got="an empty list")
        out[tid] = sorted(windows)
    return out


def active(windows: dict, tid: int, t: int, mode: str) -> bool:
    """Whether object ``tid`` is masked at frame ``t`` under ``mode``."""
    w = windows.get(tid)
    if not w or mode == "hands":
        return False
    if mode == "all":
        return True
    if mode == "cumulative":
        return t >= w[0][0]
    if mode == "dynamic":
        if any(end is None for _, end in w):
            raise MaskAttnError(f'interaction windows (start, end) for track {tid} in mode="dynamic"',
                                got="only an onset frame", fix="give windows, or use mode='cumulative'")
        return any(start <= t <= end for start, end in w)
    raise MaskAttnError(f"mode in {MODES}", got=repr(mode))
