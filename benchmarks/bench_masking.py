"""What a user's masked forward costs (issue 27): the call as ``reconstruct`` and the README make it.

    python benchmarks/bench_masking.py [--quick] [--write]

Rows, each A/B interleaved in one process (medians of per-round ratios to the unmasked forward):
- the stand-in (16 frames of 16×16 patches, dim 384, 17 % masked), ``auto``: a block opened per forward
  (``with mask_dynamic(model, masks): model(images)``, set-up included), a block held open over 5 forwards,
  and both again beside a CPU-bound process on each core (at load);
- the block's set-up alone (enter + exit, no forward) and the per-forward view-order check alone, each as a
  share of the unmasked forward;
- the real families' small builds (``maskattn.models.upstream``) at S = 8 frames of 224×224, f ≈ 0.15: ``auto``, each
  backend and ``heads=True``, a block per forward, beside the floor: the unmasked forward under a no-op
  ``TorchFunctionMode`` (what seeing every op costs in Python); a family whose code is not importable here says so;
- the learned model (``maskattn.models.learned``, its shipped weights) at S = 8 frames of 96×128, the same calls.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import interleaved, machine, write_result  # noqa: E402

from maskattn import mask_dynamic  # noqa: E402
from maskattn.masking import images as order  # noqa: E402

START, END = "<!-- masking:start -->", "<!-- masking:end -->"
HELD = 5  # forwards per held-open block


def _hog(stop):
    x = 0
    while not stop.is_set():
        x = (x * 31 + 7) % 1000003


class Load:
    """A CPU-bound process per core for the duration of the block (the benchmark at load)."""

    def __enter__(self):
        self.stop = mp.Event()
        self.procs = [mp.Process(target=_hog, args=(self.stop,), daemon=True) for _ in range(os.cpu_count() or 1)]
        for p in self.procs:
            p.start()
        time.sleep(1.0)
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for p in self.procs:
            p.join(5)


def _standin():
    from maskattn.testing import TinyReconstructor

    torch.manual_seed(0)
    model = TinyReconstructor(patch_size=14, dim=384, heads=6, depth=2, global_tokens=1).eval()
    images = torch.rand(1, 16, 3, 224, 224)
    tok = torch.rand(1, 16, 16, 16, generator=torch.Generator().manual_seed(1)) < 0.17
    return model, images, tok.repeat_interleave(14, 2).repeat_interleave(14, 3)


class _NoOpMode(torch.overrides.TorchFunctionMode):
    """Every op through a Python ``TorchFunctionMode`` that does nothing else: the floor of what a block costs (its
    watcher is such a mode, seeing every op so that no attention call escapes it)."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        return func(*args, **(kwargs or {}))


def _calls(model, images, masks, run=lambda m, x: m(x)):
    def plain():
        with torch.no_grad():
            run(model, images)

    def per_forward(**kw):
        def f():
            with torch.no_grad(), mask_dynamic(model, masks, **kw):
                run(model, images)
        return f

    def held():  # one block, HELD forwards: the time per forward is reported
        with torch.no_grad(), mask_dynamic(model, masks):
            for _ in range(HELD):
                run(model, images)
    return plain, per_forward, held


def _variants(model, images, masks, run=lambda m, x: m(x)) -> dict:
    """The calls a family row times: unmasked, a no-op mode (the floor), ``auto``, each backend, ``heads=True``."""
    plain, per_forward, _ = _calls(model, images, masks, run)

    def mode_only():
        with torch.no_grad(), _NoOpMode():
            run(model, images)

    return {"unmasked": plain, "no-op mode": mode_only, "auto": per_forward(), "bias": per_forward(backend="bias"),
            "compact": per_forward(backend="compact"), "heads=True": per_forward(heads=True)}


def standin_rows(repeats: int) -> dict:
    model, images, masks = _standin()
    plain, per_forward, held = _calls(model, images, masks)

    def plain_held():
        for _ in range(HELD):
            plain()

    out = {}
    for label, ctx in (("no added load", None), ("beside a CPU hog per core", Load)):
        if ctx is None:
            res = interleaved({"unmasked": plain, "auto, block per forward": per_forward(),
                               "unmasked x5": plain_held, "auto, block held over 5": held}, repeats=repeats)
        else:
            with ctx():
                res = interleaved({"unmasked": plain, "auto, block per forward": per_forward(),
                                   "unmasked x5": plain_held, "auto, block held over 5": held}, repeats=repeats)
        held_ratio = _paired(res["auto, block held over 5"], res["unmasked x5"])
        out[label] = {"unmasked_s": res["unmasked"]["median_s"], "per_forward": res["auto, block per forward"]["ratio"],
                      "held": held_ratio, "load": os.getloadavg()[0]}

    def setup():
        with mask_dynamic(model, masks):
            pass

    consumed = ((images.flatten(0, 1) - 0.5) / 0.25)  # a normalised copy: the fingerprint path
    frames = order.frames_of([images], 1, 16)
    check = lambda: order.check_order(consumed, frames, "bs", "bench")  # noqa: E731
    same = lambda: order.check_order(images.flatten(0, 1), frames, "bs", "bench")  # noqa: E731
    parts = interleaved({"unmasked": plain, "set-up": setup, "order check (fingerprints)": check,
                         "order check (the input itself)": same}, repeats=repeats)
    out["parts"] = {k: parts[k]["ratio"] for k in parts if k != "unmasked"}
    with Load():
        loaded = interleaved({"unmasked": plain, "order check (fingerprints)": check}, repeats=repeats)
    out["parts"]["order check (fingerprints), at load"] = loaded["order check (fingerprints)"]["ratio"]
    return out


def _paired(a, b):
    import statistics

    return statistics.median(x / y for x, y in zip(a["times"], b["times"]))


def family_rows(repeats: int, frames: int = 8, size: int = 224, f: float = 0.15) -> list[dict]:
    from maskattn.models.upstream import FAMILIES, availability, build

    rows, avail = [], availability()
    for name in FAMILIES:
        if avail[name] is not None:
            rows.append({"family": name, "skipped": "code not importable here"})
            continue
        fam = build(name, seed=0)
        images = fam.example(frames=frames, height=size, width=size)
        P = 14
        g = torch.Generator().manual_seed(2)
        tok = torch.rand(1, frames, size // P, size // P, generator=g) < f
        masks = tok.repeat_interleave(P, 2).repeat_interleave(P, 3)
        fns = _variants(fam.model, images, masks, fam.run)
        try:
            res = interleaved(fns, repeats=repeats, warmup=1)
        except Exception as err:  # a family the benchmark cannot run is a row saying why, not a crash
            rows.append({"family": name, "skipped": f"{type(err).__name__}: {str(err).splitlines()[0][:120]}"})
            continue
        rows.append({"family": name, "unmasked_s": res["unmasked"]["median_s"], "masked": float(tok.float().mean()),
                     **{k: res[k]["ratio"] for k in fns if k != "unmasked"}})
    rows.append(learned_row(repeats, frames, f))
    return rows


def learned_row(repeats: int, frames: int = 8, f: float = 0.15, size: tuple = (96, 128)) -> dict:
    """The learned model (its shipped weights, ``maskattn.models.checkpoint``) at the demo's 96×128, the same calls."""
    from maskattn.models.checkpoint import load_learned

    model, _ = load_learned()
    model.eval()
    P, (H, W) = model.patch_size, size
    images = torch.rand(1, frames, 3, H, W, generator=torch.Generator().manual_seed(3))
    tok = torch.rand(1, frames, H // P, W // P, generator=torch.Generator().manual_seed(2)) < f
    masks = tok.repeat_interleave(P, 2).repeat_interleave(P, 3)
    fns = _variants(model, images, masks)
    res = interleaved(fns, repeats=repeats, warmup=1)
    return {"family": f"learned (shipped weights, {H}×{W})", "unmasked_s": res["unmasked"]["median_s"],
            "masked": float(tok.float().mean()), **{k: res[k]["ratio"] for k in fns if k != "unmasked"}}


def table(res: dict) -> str:
    m = res["machine"]
    lines = [f"Machine: {m['machine']}, {m['cpus']} CPU threads, Python {m['python']}, torch {m['torch']}; run {m['date']}; "
             f"{res['repeats']} rounds. Ratios: masked ÷ unmasked forward, medians of per-round ratios.", "",
             "| stand-in, auto | unmasked s | block per forward | block held over 5 forwards | 1-min load |", "|---|---|---|---|---|"]
    for label in ("no added load", "beside a CPU hog per core"):
        r = res["standin"][label]
        lines.append(f"| {label} | {r['unmasked_s']:.3f} | {r['per_forward']:.3f}× | {r['held']:.3f}× | {r['load']:.1f} |")
    lines += ["", "| part of a masked forward (stand-in) | ÷ unmasked forward |", "|---|---|"]
    lines += [f"| {k} | {100 * v:.2f} % |" for k, v in res["standin"]["parts"].items()]
    lines += ["", "| family (small build, S = 8, 224², f ≈ 0.15; learned: S = 8 at its size) | unmasked s | "
              "no-op mode (the floor) | auto | bias | compact | heads=True |", "|---|---|---|---|---|---|---|"]
    for r in res["families"]:
        if "skipped" in r:
            lines.append(f"| {r['family']} | not measured: {r['skipped']} | | | | | |")
        else:
            floor = f"{r['no-op mode']:.3f}×" if "no-op mode" in r else "—"
            lines.append(f"| {r['family']} | {r['unmasked_s']:.3f} | {floor} | {r['auto']:.3f}× | {r['bias']:.3f}× | "
                         f"{r['compact']:.3f}× | {r['heads=True']:.3f}× |")
    return "\n".join(lines)


def main(quick: bool = False) -> dict:
    repeats = 3 if quick else 9
    return {"machine": machine(), "repeats": repeats, "standin": standin_rows(repeats),
            "families": family_rows(repeats)}


if __name__ == "__main__":
    res = main("--quick" in sys.argv)
    print(table(res))
    if "--write" in sys.argv:
        write_result("masking", res, START, END, table(res), "### What a user's masked forward costs (`bench_masking.py`)\n\n")
