"""What masking costs in attention: SDPA alone, the stand-in end to end, hook cost per call, extra memory.

    python benchmarks/bench_attention.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import interleaved, machine, paired_ratio  # noqa: E402

from maskattn import TokenLayout, mask_dynamic  # noqa: E402
from maskattn.testing import TinyReconstructor  # noqa: E402


class BenchAttention(torch.nn.Module):
    """Attention over fixed q, k, v: so the benchmark times SDPA plus maskattn's machinery and nothing else."""

    def __init__(self, q, k, v):
        super().__init__()
        self.q, self.k, self.v = q, k, v

    def forward(self, x):
        return F.scaled_dot_product_attention(self.q, self.k, self.v)


class Holder(torch.nn.Module):
    def __init__(self, attn):
        super().__init__()
        self.attention = attn

    def forward(self, x):
        return self.attention(x)


def sdpa_case(B, H, N, D, f, prefix=0, S=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(B, H, N, D, generator=g) for _ in range(3))
    rows = B
    hw = N - prefix
    side = int(hw ** 0.5)
    h, w = (side, hw // side) if side * (hw // side) == hw else (1, hw)
    tok = torch.rand(1, rows, h, w, generator=g) < f
    layout = TokenLayout(prefix=prefix)
    model = Holder(BenchAttention(q, k, v))
    keymask = torch.cat([torch.zeros(rows, prefix, dtype=torch.bool), tok.reshape(rows, -1)], 1)
    keep = ~keymask[:, None, None, :]
    kept_idx = (~keymask[0]).nonzero().squeeze(1)
    x = torch.zeros(1)
    R = 10  # calls per round; a block is opened once per round (its set-up, ~0.1 ms, is spread over R calls)
    sdpa = torch._C._nn.scaled_dot_product_attention  # the builtin itself

    def repeat(fn):
        def run():
            for _ in range(R):
                fn()
        return run

    def ours(name):
        def run():
            with mask_dynamic(model, tok, patch_size=1, layout=layout, backend=name):
                for _ in range(R):
                    model(x)
        return run

    fns = {
        "unmasked SDPA": repeat(lambda: sdpa(q, k, v)),
        "unmasked SDPA again": repeat(lambda: sdpa(q, k, v)),  # A/A control: the noise floor of this machine
        "raw masked SDPA": repeat(lambda: sdpa(q, k, v, attn_mask=keep)),
        "maskattn bias": ours("bias"),
        "maskattn compact": ours("compact"),
    }
    if B == 1:
        fns["raw index_select"] = repeat(lambda: sdpa(q, k.index_select(2, kept_idx), v.index_select(2, kept_idx)))
    return fns, float(keymask.float().mean())


def bench_sdpa(repeats):
    rows = []
    cases = [(1, 6, 2048, 64, 0.2, 0), (1, 6, 2048, 64, 0.5, 0), (1, 6, 4096, 64, 0.2, 0), (1, 6, 4096, 64, 0.5, 0),
             (8, 6, 261, 64, 0.2, 5)]
    for B, H, N, D, f, prefix in cases:
        fns, frac = sdpa_case(B, H, N, D, f, prefix)
        res = interleaved(fns, repeats=repeats)
        for r in res.values():
            r["median_s"] /= 10  # per call
        res["bias_vs_raw"] = paired_ratio(res["maskattn bias"], res["raw masked SDPA"])
        if "raw index_select" in res:
            res["compact_vs_index_select"] = paired_ratio(res["maskattn compact"], res["raw index_select"])
        for r in res.values():
            if isinstance(r, dict):
                r.pop("times", None)
        rows.append({"B": B, "H": H, "N": N, "D": D, "masked": round(frac, 3), **res})
    return rows


def _standin_case(**model_kw):
    """The stand-in at 16 frames of 16×16 patches (dim 384, 6 heads), images and masks with ~17 % of tokens dynamic."""
    torch.manual_seed(0)
    model = TinyReconstructor(patch_size=14, dim=384, heads=6, depth=2, **model_kw)
    images = torch.rand(1, 16, 3, 224, 224)
    g = torch.Generator().manual_seed(1)
    tok = torch.rand(1, 16, 16, 16, generator=g) < 0.17
    return model, images, tok.repeat_interleave(14, 2).repeat_interleave(14, 3), tok


def bench_standin(repeats):
    model, images, masks, tok = _standin_case(global_tokens=1)

    def masked(backend):
        def run():
            with torch.no_grad(), mask_dynamic(model, masks, backend=backend):
                model(images)
        return run

    def plain():
        with torch.no_grad():
            model(images)

    res = interleaved({"unmasked": plain, "bias": masked("bias"), "compact": masked("compact"), "auto": masked("auto")},
                      repeats=repeats)
    for r in res.values():
        r.pop("times", None)
    return {"frames": 16, "patches": "16x16", "dim": 384, "heads": 6, "masked": round(float(tok.float().mean()), 3), **res}


def bench_heads(repeats):
    """heads=True against heads=False on the stand-in with a pooled pose head and a convolutional dense head."""
    model, images, masks, tok = _standin_case(pose_head="pooled", dense_head="conv")

    def masked(heads):
        def run():
            with torch.no_grad(), mask_dynamic(model, masks, heads=heads):
                model(images)
        return run

    res = interleaved({"heads=False": masked(False), "heads=True": masked(True)}, repeats=repeats)
    for r in res.values():
        r.pop("times", None)
    return {"frames": 16, "masked": round(float(tok.float().mean()), 3), **res}


def bench_hooks(repeats):
    """Per-call machinery cost on a tiny attention (2 rows × 6 keys): masked module − plain module, minus what the
    masked SDPA kernel itself costs more than the unmasked one (raw masked − raw SDPA). Both modules are timed in
    turn each round, the masked one inside a block held open (its set-up is reported apart)."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 1, 6, 16, generator=g) for _ in range(3))
    plain, masked = Holder(BenchAttention(q, k, v)), Holder(BenchAttention(q, k, v))
    tok = torch.zeros(1, 2, 1, 4, dtype=torch.bool)
    tok[..., 0] = True
    keep = torch.ones(2, 1, 1, 6, dtype=torch.bool)
    keep[..., 2] = False
    x, inner = torch.zeros(1), 500
    sdpa = torch._C._nn.scaled_dot_product_attention

    def many(fn):
        def run():
            for _ in range(inner):
                fn()
        return run

    with torch.no_grad():
        with mask_dynamic(masked, tok, patch_size=1, layout=TokenLayout(prefix=2), backend="bias"):
            res = interleaved({"plain": many(lambda: plain(x)), "masked": many(lambda: masked(x)),
                               "raw": many(lambda: sdpa(q, k, v)), "raw masked": many(lambda: sdpa(q, k, v, attn_mask=keep))},
                              repeats=repeats)

        def enter_exit():
            with mask_dynamic(masked, tok, patch_size=1, layout=TokenLayout(prefix=2)):
                pass

        t_setup = interleaved({"x": enter_exit}, repeats=repeats)["x"]["median_s"]
    us = {n: r["median_s"] / inner * 1e6 for n, r in res.items()}
    kernel = us["raw masked"] - us["raw"]
    return {"per_call_us": us["masked"] - us["plain"] - kernel, "masked_kernel_extra_us": kernel,
            "module_plain_us": us["plain"], "module_masked_us": us["masked"], "block_setup_us": t_setup * 1e6}


def bench_memory(N=16384, H=1, D=64):
    from torch.profiler import ProfilerActivity, profile

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, H, N, D, generator=g) for _ in range(3))
    tok = torch.rand(1, 1, 128, 128, generator=g) < 0.2
    model = Holder(BenchAttention(q, k, v))
    x = torch.zeros(1)

    def allocated(fn):
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            fn()
        events = prof.key_averages()
        return sum(max(e.self_cpu_memory_usage, 0) for e in events)

    def masked():
        with mask_dynamic(model, tok, patch_size=1, layout=TokenLayout(), backend="bias"):
            model(x)

    base = allocated(lambda: model(x))
    ours = allocated(masked)
    return {"N": N, "H": H, "D": D, "allocated_unmasked_bytes": base, "allocated_masked_bytes": ours,
            "extra_bytes": ours - base}


def main(quick: bool = False) -> dict:
    repeats = 5 if quick else 15
    out = {"machine": machine(), "sdpa": bench_sdpa(repeats), "standin": bench_standin(max(3, repeats // 3)),
           "hooks": bench_hooks(repeats), "heads": bench_heads(repeats), "memory": bench_memory()}
    return out


if __name__ == "__main__":
    print(json.dumps(main("--quick" in sys.argv), indent=1))
