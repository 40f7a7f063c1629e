"""How a key mask reaches SDPA: ``bias`` (a broadcast (rows, 1, 1, N) mask) or ``compact`` (drop masked keys).

Both give masked keys exactly zero weight. ``bias`` keeps the kernel's shapes and adds an O(N) mask;
``compact`` gathers the kept keys and values first, so the attention costs in proportion to what is
kept — it wins for long global sequences and loses to the gather's cost on short frame rows.
``auto`` picks per call (``choose``).
"""

from __future__ import annotations

import torch

BACKENDS = ("auto", "bias", "compact")

# Calibrated by benchmarks/bench_sdpa.py on CPU (see benchmarks/README.md): dropping keys pays off for
# long key sequences with a sizeable masked fraction; short frame rows are dominated by the gather.
COMPACT_MIN_KEYS = 2048
COMPACT_MIN_FRACTION = 0.10


def choose(backend: str, n_keys: int, masked_fraction: float, model_mask: bool) -> str:
    """The backend to use for one call: ``compact`` only where it is both valid and faster."""
    if backend != "auto":
        return "bias" if (backend == "compact" and model_mask) else backend
    if model_mask:
        return "bias"
    return "compact" if (n_keys >= COMPACT_MIN_KEYS and masked_fraction >= COMPACT_MIN_FRACTION) else "bias"


def combine(keep: torch.Tensor, attn_mask, is_causal: bool, q: torch.Tensor, k: torch.Tensor):
    """Merge our key keep-mask (rows, …, 1, N) with the model's own ``attn_mask`` / ``is_causal``.

    Returns a mask SDPA accepts (bool where the model's is bool or absent, else float in its dtype).
    Query rows that the *combination* would leave with no key keep the model's own mask, so no row is
    ever fully masked by us (no NaN, no silent zero rows).
    """
    if is_causal:
        L, N = q.shape[-2], k.shape[-2]
        causal = torch.ones(L, N, dtype=torch.bool, device=q.device).tril()
        attn_mask = causal if attn_mask is None else _as_keep(attn_mask) & causal
    if attn_mask is None:
        return keep
    if attn_mask.dtype == torch.bool:
        merged = attn_mask & keep
        dead = ~merged.any(dim=-1, keepdim=True)
        return torch.where(dead, attn_mask, merged)
    bias = attn_mask.masked_fill(~keep, float("-inf"))
    dead = torch.isneginf(bias).all(dim=-1, keepdim=True)
    return torch.where(dead, attn_mask, bias)


def _as_keep(mask: torch.Tensor) -> torch.Tensor:
    return mask if mask.dtype == torch.bool else ~torch.isneginf(mask)


def _gather_keys(t: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """t (rows, …, N, D) → (rows, …, n, D) at key indices ``order`` (rows, n)."""
    rows, n = order.shape
    index = order.view((rows,) + (1,) * (t.ndim - 3) + (n, 1)).expand(*t.shape[:-2], n, t.shape[-1])
    return t.gather(-2, index)


def compact_sdpa(func, q, k, v, keymask: torch.Tensor, **kw):
    """SDPA over the kept keys only. ``keymask`` (rows, N) True = masked; k, v (rows, …, N, D).

    With one row (global attention) the kept keys are taken with one ``index_select``; with several rows
    that keep different counts, every row is padded to the largest kept count and only the padding is
    masked. Kept keys stay in their original order.
    """
    rows, N = keymask.shape
    keep = ~keymask
    if rows == 1:
        idx = keep[0].nonzero().squeeze(1)
        return func(q, k.index_select(-2, idx), v.index_select(-2, idx), **kw)
    counts = keep.sum(dim=1)
    n_max = int(counts.max())
    order = torch.argsort(keymask.to(torch.int8), dim=1, stable=True)[:, :n_max]
    k, v = _gather_keys(k, order), _gather_keys(v, order)
    if bool((counts == n_max).all()):
        return func(q, k, v, **kw)
    pad_keep = torch.arange(n_max, device=k.device).unsqueeze(0) < counts.unsqueeze(1)
    return func(q, k, v, attn_mask=pad_keep.view((rows,) + (1,) * (k.ndim - 3) + (1, n_max)), **kw)
