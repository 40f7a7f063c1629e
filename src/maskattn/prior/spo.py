"""Onsets from subject–predicate–object clip predictions (the paper's A1).

A skill segmentor cuts the video into clips and predicts (subject, predicate, object) for each. Clips
whose predicate induces motion (pick_up, place, open, close, pour, …) give their object an
interaction window; the first window's start is the onset. Object names are matched to track names.

Example::

    >>> clips = [{"start": 10, "end": 20, "subject": "hand", "predicate": "pick up", "object": "cup"},
    ...          {"start": 30, "end": 35, "subject": "hand", "predicate": "look at", "object": "box"}]
    >>> onsets_from_spo(clips, names={3: "cup", 4: "box"})
    {3: [(10, 20)]}
"""

from __future__ import annotations

import re

from maskattn.errors import MaskAttnError

__all__ = ["MOTION_PREDICATES", "onsets_from_spo"]

MOTION_PREDICATES = frozenset({
    "pick_up", "pickup", "take", "grab", "lift", "place", "put", "put_down", "put_back", "move", "carry",
    "open", "close", "pour", "turn", "turn_on", "turn_off", "push", "pull", "insert", "remove", "shake",
    "stir", "flip", "rotate", "throw", "hold",
})


def _norm(text: str) -> str:
    return re.sub(r"[\s\-]+", "_", str(text).strip().lower())


def _base(name: str) -> str:
    return re.sub(r"[_\s]*\d+$", "", _norm(name))


def onsets_from_spo(clips, names: dict, *, predicates=MOTION_PREDICATES, fps: float | None = None,
                    units: str = "frames") -> dict[int, list[tuple[int, int]]]:
    """{track_id: merged windows} for every track whose name matches the object of a motion-inducing clip.

    ``clips``: records with ``start``, ``end``, ``predicate``, ``object`` (``subject`` optional);
    ``units``: ``"frames"`` or ``"seconds"`` (then ``fps`` is required). A track named ``cup_2`` matches
    the object ``cup`` when no track is named exactly ``cup``.
    """
    if units not in ("frames", "seconds"):
        raise MaskAttnError('units "frames" or "seconds"', got=repr(units))
    if units == "seconds" and not fps:
        raise MaskAttnError("fps for clip times in seconds", got=repr(fps))
    wanted = {_norm(p) for p in predicates}
    by_name: dict[str, list[int]] = {}
    for tid, name in names.items():
        by_name.setdefault(_norm(name), []).append(int(tid))
    windows: dict[int, list[tuple[int, int]]] = {}
    for k, clip in enumerate(clips):
        for key in ("start", "end", "predicate", "object"):
            if key not in clip:
                raise MaskAttnError("clip records with start, end, predicate, object", got=f"clip {k} without {key!r}")
        if _norm(clip["predicate"]) not in wanted:
            continue
        scale = fps if units == "seconds" else 1
        start, end = int(round(float(clip["start"]) * scale)), int(round(float(clip["end"]) * scale))
        if end < start or start < 0:
            raise MaskAttnError("clips with 0 <= start <= end", got=f"clip {k}: start={clip['start']}, end={clip['end']}")
        obj = _norm(clip["object"])
        tracks = by_name.get(obj) or [tid for n, ids in by_name.items() if _base(n) == obj for tid in ids]
        for tid in tracks:
            windows.setdefault(tid, []).append((start, end))
    return {tid: _merge(w) for tid, w in sorted(windows.items())}


def _merge(windows):
    merged = []
    for s, e in sorted(windows):
        if merged and s <= merged[-1][1] + 1:
            merged[-1] = (merged[-1][0], max(merged[-1][1], e))
        else:
            merged.append((s, e))
    return merged
