"""What masking costs on a GPU: masked ÷ unmasked forward per backend and precision, peak memory, a reconstruct chunk.

    python benchmarks/bench_gpu.py            # on a machine with CUDA: measures, rewrites benchmarks/README.md's table
    python benchmarks/bench_gpu.py --quick    # S = 8 only (a smoke run of a few minutes)
    python benchmarks/bench_gpu.py --no-gpu   # writes the table as "not measured: no GPU lent"

Models: the stand-in (``TinyReconstructor``, dim 64) and a VGGT-sized build of it (24 frame + 24 global
blocks, dim 1024, 16 heads, patch 14, random weights) at 392×518 (28×37 patches), S = 8, 16, 32 frames,
a dynamic fraction f of patches of 0.15 and 0.4; every backend of ``mask_dynamic``; fp32 and bf16
autocast. It also times single attention calls per backend (frame rows and one global row, bf16) and
rewrites the ``cuda`` entry of ``src/maskattn/masking/calibration.json`` — the table ``backend="auto"``
chooses from on CUDA — from the fastest backend per call (``derive_rules``). Each masked forward is timed against the unmasked forward in the same rounds (``interleaved``);
memory is the peak of ``torch.cuda.max_memory_allocated`` over one forward. Without CUDA it exits with a
message (status 2) and measures nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import interleaved, machine, put_block  # noqa: E402

START, END = "<!-- gpu:start -->", "<!-- gpu:end -->"
HEADING = "### On a GPU (`bench_gpu.py`)\n\n"
README = Path(__file__).resolve().parent / "README.md"
HW = (392, 518)
BACKENDS = ("auto", "bias", "compact", "flex")
CALIBRATION = Path(__file__).resolve().parents[1] / "src" / "maskattn" / "masking" / "calibration.json"
NOT_MEASURED = ("not measured: no GPU lent (run `python benchmarks/bench_gpu.py` on a CUDA machine to fill this "
                "table: masked ÷ unmasked forward per backend, fp32 / bf16, peak memory, a reconstruct chunk)")


def _models():
    from maskattn.testing import TinyReconstructor

    return {"standin": lambda: TinyReconstructor(),
            "vggt-sized": lambda: TinyReconstructor(dim=1024, depth=24, heads=16, cross_attention=False)}


def _case(S, f, device):
    g = torch.Generator().manual_seed(S)
    images = torch.rand(1, S, 3, *HW, generator=g).to(device)
    h, w = HW[0] // 14, HW[1] // 14
    tokens = torch.rand(1, S, h, w, generator=g) < f
    masks = tokens.repeat_interleave(14, 2).repeat_interleave(14, 3)
    return images, masks


def _peak(fn) -> int:
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated()


def measure(sizes, fractions, repeats) -> list[dict]:
    from maskattn import mask_dynamic

    rows = []
    for name, make in _models().items():
        model = make().eval().cuda()
        for precision, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
            for S in sizes:
                for f in fractions:
                    images, masks = _case(S, f, "cuda")

                    def forward(backend=None):
                        ctx = torch.autocast("cuda", dtype=dtype) if dtype else torch.autocast("cuda", enabled=False)
                        with torch.no_grad(), ctx:
                            if backend is None:
                                model(images)
                            else:
                                with mask_dynamic(model, masks, backend=backend):
                                    model(images)
                        torch.cuda.synchronize()

                    fns = {"unmasked": forward, **{b: (lambda b=b: forward(b)) for b in BACKENDS}}
                    t = interleaved(fns, repeats=repeats, warmup=2)
                    base_mem = _peak(forward)
                    for b in BACKENDS:
                        rows.append({"model": name, "precision": precision, "S": S, "f": f, "backend": b,
                                     "unmasked_ms": 1e3 * t["unmasked"]["median_s"], "ratio": t[b]["ratio"],
                                     "peak_gb": base_mem / 1e9,
                                     "extra_mem": _peak(lambda b=b: forward(b)) / base_mem - 1})
                    print(rows[-1], flush=True)
        model = None  # freed before the next model is built (a del would leave the closures above a name to miss)
        torch.cuda.empty_cache()
    return rows


def chunk_rows(S: int) -> list[dict]:
    """A full reconstruct chunk of the stand-in on CUDA (its frames' preprocessing, forward, outputs to the host)."""
    import time

    import numpy as np

    from maskattn.recon.device import resolve
    from maskattn.testing import StandinReconstructor

    out = []
    images = np.random.default_rng(0).integers(0, 255, (S, *HW, 3), np.uint8)
    masks = np.zeros((S, *HW), bool)
    masks[:, : HW[0] // 3] = True
    for precision in ("fp32", "bf16"):
        recon = StandinReconstructor(placement=resolve("cuda", precision))
        for suppression, m in (("none", None), ("gating", masks)):
            recon(np.arange(S), images, m, suppression)  # warm-up (and the model's one move to the GPU)
            t = time.perf_counter()
            recon(np.arange(S), images, m, suppression)
            out.append({"precision": precision, "suppression": suppression, "S": S, "s": time.perf_counter() - t})
    return out


def call_rows(sizes, fractions, repeats) -> list[dict]:
    """Milliseconds of one masked attention call per backend: S frame rows of 28·37 keys, and 1 global row of S·28·37."""
    import time

    from maskattn import TokenLayout, mask_dynamic

    class Call(torch.nn.Module):
        def forward(self, x):
            q = x.view(x.shape[0], x.shape[1], 16, 64).transpose(1, 2)
            return torch.nn.functional.scaled_dot_product_attention(q, q, q)

    class One(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.attention = Call()

        def forward(self, x):
            return self.attention(x)

    model, out = One().cuda(), []
    h, w = HW[0] // 14, HW[1] // 14
    for S in sizes:
        for f in fractions:
            tokens = torch.rand(1, S, h, w, generator=torch.Generator().manual_seed(S)) < f
            for rows in (S, 1):  # frame attention (S rows of h·w keys), global attention (1 row of S·h·w)
                x = torch.randn(rows, S * h * w // rows, 1024, device="cuda", dtype=torch.bfloat16)
                for b in ("bias", "compact", "flex"):  # one block per backend, as a forward's layers share one
                    with torch.no_grad(), mask_dynamic(model, tokens, patch_size=1, layout=TokenLayout(), backend=b):
                        times = []
                        for i in range(repeats + 3):
                            torch.cuda.synchronize()
                            t = time.perf_counter()
                            model(x)
                            torch.cuda.synchronize()
                            if i >= 3:  # after warm-up (flex compiles on its first call of a shape)
                                times.append(time.perf_counter() - t)
                    out.append({"n_keys": x.shape[1], "rows": rows, "f": f, "backend": b,
                                "ms": 1e3 * sorted(times)[len(times) // 2]})
    return out


def derive_rules(calls) -> list[dict]:
    """The ``rules`` of a calibration entry from ``call_rows``: for each backend other than ``bias`` that is the
    fastest somewhere, the smallest key count from which it is fastest at every measured longer call and every
    fraction at or above the smallest fraction where that holds.

    >>> calls = [{"n_keys": n, "f": f, "backend": b, "ms": ms} for n, f, b, ms in
    ...          [(1000, .1, "bias", 1), (1000, .1, "compact", 2), (9000, .1, "bias", 9), (9000, .1, "compact", 5)]]
    >>> derive_rules(calls)
    [{'backend': 'compact', 'min_keys': 9000, 'min_fraction': 0.1}]
    """
    best: dict = {}
    for c in calls:
        key = (c["n_keys"], c["f"])
        if key not in best or c["ms"] < best[key][1]:
            best[key] = (c["backend"], c["ms"])
    fractions = sorted({f for _, f in best})
    rules = []
    for backend in ("flex", "compact"):
        for fmin in fractions:
            keys = sorted({n for n, f in best if f >= fmin})
            start = None
            for n in reversed(keys):
                if all(best[(n, f)][0] == backend for f in fractions if f >= fmin and (n, f) in best):
                    start = n
                else:
                    break
            if start is not None:
                rules.append({"backend": backend, "min_keys": int(start), "min_fraction": float(fmin)})
                break
    return rules


def write_calibration(calls, info, path=CALIBRATION) -> dict:
    """Rewrite the ``cuda`` entry of the package's calibration table from ``call_rows`` (the others kept)."""
    from maskattn.atomic import atomic_path
    from maskattn.masking import calibration

    table = calibration.check(json.loads(Path(path).read_text()))
    table["cuda"] = {"calibrated": True,
                     "source": f"benchmarks/bench_gpu.py on {info.get('gpu', 'a GPU')}, torch {info.get('torch')}, "
                               f"{info.get('date')}: the fastest backend per attention call (bf16)",
                     "rules": derive_rules(calls), "otherwise": "bias"}
    calibration.check(table)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(table, indent=2) + "\n")
    return table["cuda"]


def table(rows, chunks, info) -> str:
    if not rows:
        return NOT_MEASURED
    lines = [f"{info.get('gpu', '')}, torch {info['torch']}, {info['date']}", "",
             "| model | precision | S | f | backend | unmasked ms | masked ÷ unmasked | peak GB | extra memory |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['precision']} | {r['S']} | {r['f']} | {r['backend']} | {r['unmasked_ms']:.1f} | "
                     f"{r['ratio']:.3f}× | {r['peak_gb']:.2f} | {100 * r['extra_mem']:.2f} % |")
    if chunks:
        lines += ["", "| reconstruct chunk (stand-in) | precision | S | seconds |", "|---|---|---|---|"]
        lines += [f"| {c['suppression']} | {c['precision']} | {c['S']} | {c['s']:.3f} |" for c in chunks]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="S = 8 only")
    p.add_argument("--no-gpu", action="store_true", help="write the table as not measured")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)
    if args.no_gpu:
        README.write_text(put_block(README.read_text(), START, END, NOT_MEASURED, HEADING))
        return 0
    if not torch.cuda.is_available():
        print("bench_gpu.py needs a CUDA GPU (torch.cuda.is_available() is False): nothing measured. "
              "Run it on a GPU machine, or --no-gpu to write the table as not measured.", file=sys.stderr)
        return 2
    sizes = (8,) if args.quick else (8, 16, 32)
    rows = measure(sizes, (0.15, 0.4), args.repeats)
    chunks = chunk_rows(sizes[0])
    info = {**machine(), "gpu": torch.cuda.get_device_name()}
    calls = call_rows(sizes, (0.15, 0.4), args.repeats)
    print("calibration (cuda):", write_calibration(calls, info), flush=True)
    (Path(__file__).resolve().parent / "gpu_results.json").write_text(json.dumps({"machine": info, "rows": rows,
                                                                                  "chunks": chunks, "calls": calls}, indent=1))
    README.write_text(put_block(README.read_text(), START, END, table(rows, chunks, info), HEADING))
    return 0


if __name__ == "__main__":
    sys.exit(main())
