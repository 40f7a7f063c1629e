"""The one GPU script: exactness, masked ÷ unmasked time and memory, host syncs, flex compiles — in one run of ≤ 8 minutes.

    python benchmarks/bench_gpu.py            # on a machine with CUDA: every step, results in benchmarks/gpu_results.json
    python benchmarks/bench_gpu.py --quick    # S = 8 only (a smoke run of a few minutes)
    python benchmarks/bench_gpu.py --dry-run  # every step on the CPU at toy sizes (what the tests run): the script's own check
    python benchmarks/bench_gpu.py --no-gpu   # writes the README table as "not measured: no GPU lent"

Steps, each failure-isolated (a step or one backend of it that raises is recorded with its error and the rest run on),
every row not started once the time budget (``--budget-s``, 420 s: the run stays under 8 minutes but for the one
row in flight) is spent recorded as skipped, the results file rewritten after every step, cheap steps first:

1. ``exactness``: per backend (bias, compact, flex) and precision (fp32, bf16, fp16 autocast), the stand-in's static
   outputs under masking are bit-identical whatever the dynamic pixels hold, the largest masked weight (audited) is
   0, and an unmasked twin shows the same perturbation does reach them;
2. ``syncs``: host syncs (``_local_scalar_dense``, ``nonzero`` on a device tensor) and host↔device copies per
   forward on a warm block, per backend;
3. ``calls``: one attention call per backend (frame rows and one global row, bf16), from which ``derive_rules``
   makes the ``cuda`` entry of ``src/maskattn/masking/calibration.json``;
4. ``chunk``: a reconstruct chunk of the stand-in on CUDA;
5. ``forward``: masked ÷ unmasked forward time and peak memory per backend and precision (the stand-in and a
   VGGT-sized build of it, 24 + 24 blocks, dim 1024, at 392×518, S = 8 [, 16, 32], f = 0.15 and 0.4);
6. ``flex``: how many signatures compiled flex was compiled for (``maskattn.masking.backends.flex_compiles``) and
   whether any was refused at dynamo's recompile limit.

``calibration.json`` and the README table are rewritten only from a complete run — not ``--quick``, not
``--dry-run``, every step done without an error — and the calibration only with ``--write-calibration``. Without
CUDA (and without ``--dry-run``) it exits with a message (status 2) and measures nothing. Exit status 1 when any
step failed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import interleaved, machine, put_block  # noqa: E402

START, END = "<!-- gpu:start -->", "<!-- gpu:end -->"
HEADING = "### On a GPU (`bench_gpu.py`)\n\n"
README = Path(__file__).resolve().parent / "README.md"
RESULTS = Path(__file__).resolve().parent / "gpu_results.json"
HW = (392, 518)
BACKENDS = ("auto", "bias", "compact", "flex")
CALIBRATION = Path(__file__).resolve().parents[1] / "src" / "maskattn" / "masking" / "calibration.json"
NOT_MEASURED = ("not measured: no GPU lent (run `python benchmarks/bench_gpu.py` on a CUDA machine, ≤ 8 minutes, to "
                "fill this table: exactness per backend in fp32 / bf16 / fp16, masked ÷ unmasked forward and peak memory "
                "per backend, host syncs per forward, flex compiles, a reconstruct chunk; its results go to the file "
                "`--out` names. No number here is carried over from the CPU; `--dry-run` checks the script "
                "on the CPU and measures nothing)")
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def _models():
    from maskattn.testing import TinyReconstructor

    return {"standin": lambda: TinyReconstructor(),
            "vggt-sized": lambda: TinyReconstructor(dim=1024, depth=24, heads=16, cross_attention=False)}


def _case(S, f, device, hw=HW, patch=14):
    g = torch.Generator().manual_seed(S)
    images = torch.rand(1, S, 3, *hw, generator=g).to(device)
    h, w = hw[0] // patch, hw[1] // patch
    tokens = torch.rand(1, S, h, w, generator=g) < f
    masks = tokens.repeat_interleave(patch, 2).repeat_interleave(patch, 3)
    return images, masks


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _peak(fn, device) -> int | None:
    if torch.device(device).type != "cuda":
        return None
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated()


def _autocast(device, dtype):
    kind = torch.device(device).type
    return torch.autocast(kind, dtype=dtype) if dtype else torch.autocast(kind, enabled=False)


def _precisions(device):
    """The precisions to run here: fp16 autocast only on CUDA (the CPU's has no fast float16)."""
    return {k: v for k, v in PRECISIONS.items() if k != "fp16" or torch.device(device).type == "cuda"}


_DEADLINE = [float("inf")]  # time.monotonic() past which no row is started (set by run_steps from --budget-s)


def isolated(rows: list, label: dict, fn) -> None:
    """Run ``fn()`` (a dict of results) and append it to ``rows`` under ``label``; an error is recorded, not raised,
    and a row not started before the deadline is recorded as skipped (the run is then partial)."""
    if time.monotonic() > _DEADLINE[0]:
        rows.append({**label, "ok": False, "error": "skipped: the time budget was spent"})
        return
    try:
        rows.append({**label, **fn(), "ok": True})
    except Exception as err:  # noqa: BLE001 - every failure is a row of the results, the run goes on
        rows.append({**label, "ok": False, "error": f"{type(err).__name__}: {str(err)[:400]}"})
    print(rows[-1], flush=True)


def exactness_rows(device, hw=(56, 56), S=3) -> list[dict]:
    """Per backend and precision: static outputs bit-identical under masking, max masked weight, and the unmasked twin."""
    from maskattn import mask_dynamic
    from maskattn.testing import TinyReconstructor

    model = TinyReconstructor().eval().to(device)
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, S, 3, *hw, generator=g)
    masks = torch.zeros(1, S, *hw, dtype=torch.bool)
    masks[0, 0, : hw[0] // 2, : hw[1] // 2] = True
    other = images.clone()
    other[masks.unsqueeze(2).expand_as(images)] = torch.rand(int(masks.sum()) * 3, generator=g)
    images, other = images.to(device), other.to(device)
    P = model.patch_size
    static = ~masks[0].reshape(S, hw[0] // P, P, hw[1] // P, P).any(4).any(2).to(device)
    rows: list = []
    for precision, dtype in _precisions(device).items():
        def unmasked():
            with torch.no_grad(), _autocast(device, dtype):
                a, b = model(images), model(other)
            return {"unmasked_static_changes": not torch.equal(a["patch_tokens"][0][static], b["patch_tokens"][0][static])}

        isolated(rows, {"backend": "none (twin)", "precision": precision}, unmasked)
        for backend in ("bias", "compact", "flex"):
            def one(backend=backend):
                with torch.no_grad(), _autocast(device, dtype):
                    with mask_dynamic(model, masks, backend=backend, audit=True) as session:
                        a = model(images)
                    with mask_dynamic(model, masks, backend=backend):
                        b = model(other)
                same = (torch.equal(a["patch_tokens"][0][static], b["patch_tokens"][0][static])
                        and torch.equal(a["special_tokens"], b["special_tokens"]))
                used = sorted({x for r in session.report() for x in r.get("backends", [])})
                return {"static_bit_identical": bool(same), "max_masked_weight": float(session.max_masked_weight()),
                        "finite": all(bool(torch.isfinite(v).all()) for v in a.values()), "backends_used": used}

            isolated(rows, {"backend": backend, "precision": precision}, one)
    return rows


def sync_rows(device, hw=(56, 56), S=3) -> list[dict]:
    """Host syncs and host↔device copies in one warm masked forward, per backend (0 is the target)."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten

    from maskattn import mask_dynamic
    from maskattn.testing import TinyReconstructor

    class Count(TorchDispatchMode):
        """On the CPU (the dry run): ops that would sync or copy across devices, seen at the dispatcher."""
        supports_higher_order_operators = True  # flex_attention is one

        def __init__(self):
            super().__init__()
            self.syncs, self.copies = 0, 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            name = getattr(getattr(func, "overloadpacket", func), "__name__", str(func))
            ins = {t.device for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)}
            out = func(*args, **kwargs)
            if name in ("_local_scalar_dense", "nonzero", "item") and any(d.type != "cpu" for d in ins):
                self.syncs += 1
            if name in ("_to_copy", "copy_"):
                outs = {t.device for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor)}
                self.copies += int(len(ins | outs) > 1)
            return out

    class CudaSyncs:
        """On CUDA: torch's own sync debug mode, which warns at every synchronizing call (a dispatch mode would
        keep compiled flex from running compiled)."""

        def __enter__(self):
            import warnings

            self._w = warnings.catch_warnings(record=True)
            self.seen = self._w.__enter__()
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            return self

        def __exit__(self, *exc):
            torch.cuda.set_sync_debug_mode("default")
            self._w.__exit__(*exc)
            texts = [str(w.message) for w in self.seen]
            self.syncs = sum("synchroniz" in t for t in texts)
            self.copies = sum("copy" in t.lower() for t in texts)

    model = TinyReconstructor().eval().to(device)
    images, masks = _case(S, 0.3, device, hw, model.patch_size)
    rows: list = []
    for backend in ("bias", "compact", "flex"):
        def one(backend=backend):
            if backend == "flex" and torch.device(device).type != "cuda":
                return {"not_probed": "eager flex on the CPU compiles its HOP and cannot run under a dispatch mode"}
            with torch.no_grad(), mask_dynamic(model, masks, backend=backend):
                model(images)  # the block warms: layouts, key masks, compiles
                _sync(device)
                with (CudaSyncs() if torch.device(device).type == "cuda" else Count()) as c:
                    model(images)
            return {"host_syncs_per_forward": c.syncs, "host_device_copies_per_forward": c.copies,
                    "probe": "torch.cuda.set_sync_debug_mode" if torch.device(device).type == "cuda"
                             else "dispatch mode (CPU: no device to sync with)"}

        isolated(rows, {"backend": backend}, one)
    return rows


def measure(sizes, fractions, repeats, device="cuda", models=None, hw=HW) -> list[dict]:
    from maskattn import mask_dynamic

    rows = []
    for name, make in (models or _models()).items():
        model = make().eval().to(device)
        for precision, dtype in _precisions(device).items():
            for S in sizes:
                for f in fractions:
                    images, masks = _case(S, f, device, hw, model.patch_size)

                    def forward(backend=None):
                        with torch.no_grad(), _autocast(device, dtype):
                            if backend is None:
                                model(images)
                            else:
                                with mask_dynamic(model, masks, backend=backend):
                                    model(images)
                        _sync(device)

                    label = {"model": name, "precision": precision, "S": S, "f": f}

                    def timed():
                        return {"t": interleaved({"unmasked": forward, **{b: (lambda b=b: forward(b)) for b in BACKENDS}},
                                                 repeats=repeats, warmup=2), "base_mem": _peak(forward, device)}

                    base: list = []
                    isolated(base, {**label, "backend": "all"}, timed)
                    if not base[0]["ok"]:  # one backend's failure must not hide the others: each on its own
                        for b in BACKENDS:
                            isolated(rows, {**label, "backend": b},
                                     lambda b=b: {"ratio": interleaved({"unmasked": forward, b: lambda: forward(b)},
                                                                       repeats=repeats, warmup=2)[b]["ratio"]})
                        continue
                    t, base_mem = base[0]["t"], base[0]["base_mem"]
                    for b in BACKENDS:
                        def row(b=b):
                            mem = _peak(lambda: forward(b), device)
                            return {"unmasked_ms": 1e3 * t["unmasked"]["median_s"], "ratio": t[b]["ratio"],
                                    "peak_gb": base_mem / 1e9 if base_mem else None,
                                    "extra_mem": mem / base_mem - 1 if base_mem else None}
                        isolated(rows, {**label, "backend": b}, row)
        model = None  # freed before the next model is built (a del would leave the closures above a name to miss)
        if torch.device(device).type == "cuda":
            torch.cuda.empty_cache()
    return rows


def chunk_rows(S: int, device="cuda", hw=HW) -> list[dict]:
    """A full reconstruct chunk of the stand-in (its frames' preprocessing, forward, outputs to the host)."""
    import numpy as np

    from maskattn.recon.device import resolve
    from maskattn.testing import StandinReconstructor

    out: list = []
    images = np.random.default_rng(0).integers(0, 255, (S, *hw, 3), np.uint8)
    masks = np.zeros((S, *hw), bool)
    masks[:, : hw[0] // 3] = True
    for precision in ("fp32", "bf16"):
        for suppression, m in (("none", None), ("gating", masks)):
            def one(precision=precision, suppression=suppression, m=m):
                recon = StandinReconstructor(placement=resolve(str(device), precision))
                recon(np.arange(S), images, m, suppression)  # warm-up (and the model's one move to the device)
                t = time.perf_counter()
                recon(np.arange(S), images, m, suppression)
                return {"s": time.perf_counter() - t}
            isolated(out, {"precision": precision, "suppression": suppression, "S": S}, one)
    return out


def call_rows(sizes, fractions, repeats, device="cuda", hw=HW, dim=1024) -> list[dict]:
    """Milliseconds of one masked attention call per backend: S frame rows of h·w keys, and 1 global row of S·h·w."""
    from maskattn import TokenLayout, mask_dynamic

    heads = dim // 64

    class Call(torch.nn.Module):
        def forward(self, x):
            q = x.view(x.shape[0], x.shape[1], heads, 64).transpose(1, 2)
            return torch.nn.functional.scaled_dot_product_attention(q, q, q)

    class One(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.attention = Call()

        def forward(self, x):
            return self.attention(x)

    model, out = One().to(device), []
    h, w = hw[0] // 14, hw[1] // 14
    dtype = torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
    for S in sizes:
        for f in fractions:
            tokens = torch.rand(1, S, h, w, generator=torch.Generator().manual_seed(S)) < f
            for rows in (S, 1):  # frame attention (S rows of h·w keys), global attention (1 row of S·h·w)
                x = torch.randn(rows, S * h * w // rows, dim, device=device, dtype=dtype)
                for b in ("bias", "compact", "flex"):  # one block per backend, as a forward's layers share one
                    def one(b=b, x=x, tokens=tokens):
                        times = []
                        with torch.no_grad(), mask_dynamic(model, tokens, patch_size=1, layout=TokenLayout(), backend=b):
                            for i in range(repeats + 3):
                                _sync(device)
                                t = time.perf_counter()
                                model(x)
                                _sync(device)
                                if i >= 3:  # after warm-up (flex compiles on its first call of a shape)
                                    times.append(time.perf_counter() - t)
                        return {"ms": 1e3 * sorted(times)[len(times) // 2]}
                    isolated(out, {"n_keys": x.shape[1], "rows": rows, "f": f, "backend": b}, one)
    return out


def flex_rows(device) -> list[dict]:
    from maskattn.masking import backends

    return [{"device": str(device), "compiled_signatures": backends.flex_compiles(torch.device(device).type),
             "recompile_limit": backends.recompile_limit(), "policy": f"dynamic={backends.FLEX_DYNAMIC}", "ok": True}]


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
        if not c.get("ok", True):
            continue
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
    rows = [r for r in rows if r.get("ok", True)]
    if not rows:
        return NOT_MEASURED
    lines = [f"{info.get('gpu', '')}, torch {info['torch']}, {info['date']}", "",
             "| model | precision | S | f | backend | unmasked ms | masked ÷ unmasked | peak GB | extra memory |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['precision']} | {r['S']} | {r['f']} | {r['backend']} | {r['unmasked_ms']:.1f} | "
                     f"{r['ratio']:.3f}× | {r['peak_gb']:.2f} | {100 * r['extra_mem']:.2f} % |")
    chunks = [c for c in chunks if c.get("ok", True)]
    if chunks:
        lines += ["", "| reconstruct chunk (stand-in) | precision | S | seconds |", "|---|---|---|---|"]
        lines += [f"| {c['suppression']} | {c['precision']} | {c['S']} | {c['s']:.3f} |" for c in chunks]
    return "\n".join(lines)


def steps(args, device) -> list[tuple]:
    """(name, callable) of every step, in order; the dry run's are the GPU run's at toy sizes on the CPU."""
    if args.dry_run:
        from maskattn.testing import TinyReconstructor

        tiny = {"standin": lambda: TinyReconstructor(dim=32, depth=1, heads=2)}
        return [("exactness", lambda: exactness_rows(device, (28, 28), 2)),
                ("syncs", lambda: sync_rows(device, (28, 28), 2)),
                ("calls", lambda: call_rows((2,), (0.3,), 1, device, (28, 28), 64)),
                ("chunk", lambda: chunk_rows(2, device, (28, 28))),
                ("forward", lambda: measure((2,), (0.3,), 1, device, tiny, (28, 28))),
                ("flex", lambda: flex_rows(device))]
    sizes = (8,) if args.quick else (8, 16, 32)
    # the cheap steps that decide correctness first, the long forward timings last: a budget cut leaves the most
    return [("exactness", lambda: exactness_rows(device)),
            ("syncs", lambda: sync_rows(device)),
            ("calls", lambda: call_rows(sizes, (0.15, 0.4), args.repeats, device)),
            ("chunk", lambda: chunk_rows(sizes[0], device)),
            ("forward", lambda: measure(sizes, (0.15, 0.4), args.repeats, device)),
            ("flex", lambda: flex_rows(device))]


def run_steps(named, out: Path, info: dict, budget_s: float) -> dict:
    """Every step in turn, failure-isolated, within the budget; the results file rewritten after each."""
    from maskattn.atomic import atomic_path

    results = {"machine": info, "complete": False, "steps": {}}
    start = time.monotonic()
    _DEADLINE[0] = start + budget_s
    for name, fn in named:
        if time.monotonic() - start > budget_s:
            results["steps"][name] = {"status": "skipped", "why": f"the {budget_s:g} s budget was spent"}
        else:
            t = time.monotonic()
            try:
                rows = fn()
                failed = [r for r in rows if not r.get("ok", True)]
                results["steps"][name] = {"status": "failed rows" if failed else "ok", "rows": rows}
            except Exception as err:  # noqa: BLE001 - a failing step is recorded, the next one runs
                results["steps"][name] = {"status": "error", "error": f"{type(err).__name__}: {str(err)[:400]}",
                                          "traceback": traceback.format_exc()[-2000:]}
            results["steps"][name]["seconds"] = round(time.monotonic() - t, 2)
            print(f"step {name}: {results['steps'][name]['status']} ({results['steps'][name]['seconds']} s)", flush=True)
        results["complete"] = all(results["steps"].get(n, {}).get("status") == "ok" for n, _ in named)
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out) as tmp:
            Path(tmp).write_text(json.dumps(results, indent=1, default=str) + "\n")
    return results


def may_write(args, results) -> bool:
    """Whether this run may rewrite the README table and calibration.json: a complete full run on a GPU only."""
    return bool(results.get("complete")) and not args.quick and not args.dry_run


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="S = 8 only (never rewrites calibration.json or the README)")
    p.add_argument("--dry-run", action="store_true", help="every step on the CPU at toy sizes; writes only --out")
    p.add_argument("--no-gpu", action="store_true", help="write the table as not measured")
    p.add_argument("--write-calibration", action="store_true",
                   help="rewrite calibration.json's cuda entry (only from a complete full run)")
    p.add_argument("--out", type=Path, default=RESULTS, help="the results file (default benchmarks/gpu_results.json)")
    p.add_argument("--budget-s", type=float, default=420.0, help="steps not started past this many seconds are skipped")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)
    if args.no_gpu:
        README.write_text(put_block(README.read_text(), START, END, NOT_MEASURED, HEADING))
        return 0
    if not args.dry_run and not torch.cuda.is_available():
        print("bench_gpu.py needs a CUDA GPU (torch.cuda.is_available() is False): nothing measured. "
              "Run it on a GPU machine, --dry-run to check the script on the CPU, or --no-gpu to write the table as "
              "not measured.", file=sys.stderr)
        return 2
    device = "cpu" if args.dry_run else "cuda"
    # the run compiles flex for each precision, head size and sequence shape it measures (one static graph per
    # signature): more than dynamo's default 8, which maskattn refuses past. Raised for this run only, and recorded.
    limit = max(64, torch._dynamo.config.recompile_limit) if not args.dry_run else torch._dynamo.config.recompile_limit
    info = {**machine(), "gpu": torch.cuda.get_device_name() if device == "cuda" else None,
            "recompile_limit": limit,
            "mode": "dry run (CPU, toy sizes: not a measurement)" if args.dry_run else ("quick" if args.quick else "full")}
    with torch._dynamo.config.patch(recompile_limit=limit):
        results = run_steps(steps(args, device), args.out, info, args.budget_s)
    print(f"results: {args.out} ({'complete' if results['complete'] else 'partial'})", flush=True)
    if may_write(args, results):
        rows = results["steps"]["forward"]["rows"]
        README.write_text(put_block(README.read_text(), START, END, table(rows, results["steps"]["chunk"]["rows"], info),
                                    HEADING))
        if args.write_calibration:
            print("calibration (cuda):", write_calibration(results["steps"]["calls"]["rows"], info), flush=True)
    else:
        print("calibration.json and the README table left as they are (not a complete full run)", flush=True)
    return 0 if results["complete"] else 1


if __name__ == "__main__":
    sys.exit(main())
