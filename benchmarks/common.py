"""Timing helpers for the benchmarks: A/B interleaved in one process, medians of repeated runs."""

from __future__ import annotations

import platform
import statistics
import time

import torch


def machine() -> dict:
    import numpy

    return {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "cpus": torch.get_num_threads(),
            "python": platform.python_version(), "torch": torch.__version__, "numpy": numpy.__version__,
            "date": time.strftime("%Y-%m-%d")}


def interleaved(fns: dict, repeats: int = 15, warmup: int = 3) -> dict:
    """Median seconds per call of each callable, calling them in turn every round (so drift hits all alike).

    Also the median, over rounds, of each one's time divided by the first one's time in the same round.
    """
    names = list(fns)
    for _ in range(warmup):
        for n in names:
            fns[n]()
    times = {n: [] for n in names}
    for _ in range(repeats):
        for n in names:
            t = time.perf_counter()
            fns[n]()
            times[n].append(time.perf_counter() - t)
    base = names[0]
    return {n: {"median_s": statistics.median(times[n]), "times": times[n],
                "ratio": statistics.median(a / b for a, b in zip(times[n], times[base]))} for n in names}


def paired_ratio(a: dict, b: dict) -> float:
    """Median over rounds of a's time / b's time in the same round (two entries of ``interleaved``)."""
    return statistics.median(x / y for x, y in zip(a["times"], b["times"]))


def once(fn, repeats: int = 5) -> float:
    """Median seconds of ``repeats`` calls of ``fn``."""
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def put_block(text: str, start: str, end: str, md: str, heading: str = "") -> str:
    """``text`` with what lies between the markers ``start`` and ``end`` replaced by ``md`` (appended, after
    ``heading``, where the markers are not there yet): each benchmark rewrites its own table only."""
    if start in text:
        head, rest = text.split(start, 1)
        return head + start + "\n" + md + "\n" + end + rest.split(end, 1)[1]
    return text.rstrip("\n") + "\n\n" + heading + f"{start}\n{md}\n{end}\n"


def write_result(key: str, res: dict, start: str, end: str, md: str, heading: str) -> None:
    """``md`` into benchmarks/README.md between its markers and ``res`` into results.json under ``key``."""
    import json
    from pathlib import Path

    here = Path(__file__).resolve().parent
    readme = here / "README.md"
    readme.write_text(put_block(readme.read_text(), start, end, md, heading=heading))
    results = here / "results.json"
    data = json.loads(results.read_text()) if results.exists() else {}
    data[key] = res
    results.write_text(json.dumps(data, indent=1) + "\n")
