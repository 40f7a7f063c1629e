"""How a key mask reaches the attention kernel: ``bias``, ``compact`` or ``flex``; ``auto`` picks per call.

All give masked keys exactly zero weight. ``bias`` keeps the kernel's shapes and hands SDPA a
broadcast (rows, 1, 1, N) mask; ``compact`` gathers the kept keys and values first, so the attention
costs in proportion to what is kept — it wins for long global sequences and loses to the gather's
cost on short frame rows; ``flex`` runs ``torch.nn.attention.flex_attention`` with a block mask built
once per block and key-mask layout (``flex_block_mask``), so blocks of keys that are all masked are
skipped. ``auto`` picks from the device's calibration table (``maskattn.masking.calibration``).

The mask SDPA gets is boolean wherever the model's own mask is absent or boolean — at every door:
the SDPA intercept passes the key mask's ``keep`` view (or its combination with the model's boolean
mask), and the keyword doors (timm ``attn_mask``, Hugging Face ``attention_mask``) hand the module an
additive 0 / −inf bias, which a manual softmax path adds to its logits and which is swapped for its
boolean twin where the module passes it on to SDPA unchanged (``bool_twin``). SDPA converts a boolean
mask to the query's dtype itself, so on CUDA the memory-efficient kernel keeps the call; an additive
mask in another dtype (a float32 bias beside bfloat16 queries under autocast) would send it to the
math kernel. Only a model's own float mask reaches SDPA as a float mask.

``flex`` runs where flex_attention can take the call: 3- or 4-d (rows, [heads,] L, D) tensors with
one batch row per key-mask row, no mask of the model's own, no dropout; ``scale`` and ``enable_gqa``
are passed on. Anything else is refused (``MaskAttnError``; fix: ``backend="auto"``), never computed
some other way. On CUDA it runs compiled (``torch.compile(flex_attention, dynamic=False)``: the fused
kernel, compiled once per call signature, refused past dynamo's recompile limit rather than run unfused);
on the CPU it runs torch's unfused eager implementation — exact but slower than SDPA, and compiling it on
the CPU costs tens of seconds per shape — so ``auto`` never picks it there.
"""

from __future__ import annotations

import math

import torch

from maskattn.errors import MaskAttnError
from maskattn.masking import calibration

BACKENDS = ("auto", "bias", "compact", "flex")
FLEX_BLOCK = 128  # flex_attention's default sparse block (queries × keys)


def choose(backend: str, n_keys: int, masked_fraction: float, model_mask: bool, device_type: str = "cpu") -> str:
    """The backend to use for one call: ``compact`` only where it is valid, ``auto`` from the device's table.

    ``flex`` asked for is returned as it is (a call it cannot take is refused by the caller)."""
    if backend != "auto":
        return "bias" if (backend == "compact" and model_mask) else backend
    if model_mask:
        return "bias"
    return calibration.pick(device_type, n_keys, masked_fraction)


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
    """t (rows, …, N, D) → (rows, …, n, D) at key indices ``order`` (rows, n).

    Where the key axis can be merged with the rows (t laid out as (rows, N, …, D) in memory, as models that
    split one qkv projection hand it over) or every leading axis with the keys (t contiguous), the keys are
    taken with one ``index_select`` of whole rows of memory; else with ``gather``. The same values either way."""
    rows, n = order.shape
    N, mid = t.shape[-2], t.shape[1:-2]
    moved = t.movedim(-2, 1)  # (rows, N, …, D)
    if _viewable(moved, 2):  # (rows·N, …·D): each kept key one contiguous row of memory
        flat = (order + torch.arange(rows, device=order.device).unsqueeze(1) * N).reshape(-1)
        picked = moved.reshape(rows * N, -1).index_select(0, flat)
        return picked.view(rows, n, *mid, t.shape[-1]).movedim(1, -2)
    if t.is_contiguous():
        m = math.prod(mid)
        base = (torch.arange(rows * m, device=order.device) * N).view(rows, m, 1)
        flat = (base + order.unsqueeze(1)).reshape(-1)
        return t.reshape(-1, t.shape[-1]).index_select(0, flat).view(*t.shape[:-2], n, t.shape[-1])
    index = order.view((rows,) + (1,) * (t.ndim - 3) + (n, 1)).expand(*t.shape[:-2], n, t.shape[-1])
    return t.gather(-2, index)


def _viewable(t: torch.Tensor, split: int) -> bool:
    """Whether t's first ``split`` axes, and separately the rest, merge into one axis each without a copy."""
    def merges(dims):
        return all(t.stride(a) == t.stride(a + 1) * t.shape[a + 1] or t.shape[a + 1] == 1 or t.shape[a] == 1
                   for a in dims)
    return merges(range(split - 1)) and merges(range(split, t.ndim - 1))


def compact_sdpa(func, q, k, v, keymask: torch.Tensor, **kw):
    """SDPA over the kept keys only. ``keymask`` (rows, N) True = masked; k, v (rows, …, N, D).

    With one row (global attention) the kept keys are taken with one ``index_select``; with several rows
    that keep different counts, every row is padded to the largest kept count and only the padding is
    masked. Kept keys stay in their original order.
    """
    return compact_with(compact_plan(keymask), func, q, k, v, **kw)


def compact_plan(keymask: torch.Tensor, device=None) -> tuple:
    """What ``compact`` needs of a (rows, N) key mask, computed once per key mask (``KeyMask.compact``):
    ("one", kept indices) for one row; ("rows", order (rows, n_max), padding keep-mask (rows, n_max) or None).

    The kept counts decide the plan's shapes, so they are read on the host: given the key mask where it was built
    (the CPU) and the ``device`` the attention runs on, the plan is made there and uploaded once — no host sync;
    given a device mask, its counts come back in one copy, not one sync per count."""
    device = keymask.device if device is None else torch.device(device)
    rows, N = keymask.shape
    keep = ~keymask
    if rows == 1:
        return ("one", _upload(keep[0].nonzero().squeeze(1), device))
    counts = keep.sum(dim=1)
    host_counts = counts.cpu() if counts.device.type != "cpu" else counts  # the one read back
    n_max = int(host_counts.max())
    order = torch.argsort(keymask.to(torch.int8), dim=1, stable=True)[:, :n_max]
    if bool((host_counts == n_max).all()):
        return ("rows", _upload(order, device), None)
    pad_keep = torch.arange(n_max, device=keymask.device).unsqueeze(0) < counts.unsqueeze(1)
    return ("rows", _upload(order, device), _upload(pad_keep, device))


def _upload(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    return t if t.device == device else t.to(device, non_blocking=True)


def compact_with(plan: tuple, func, q, k, v, **kw):
    """``compact_sdpa`` from a prepared ``compact_plan``."""
    if plan[0] == "one":
        idx = plan[1]
        return func(q, k.index_select(-2, idx), v.index_select(-2, idx), **kw)
    _, order, pad_keep = plan
    k, v = _gather_keys(k, order), _gather_keys(v, order)
    if pad_keep is None:
        return func(q, k, v, **kw)
    rows, n_max = pad_keep.shape
    return func(q, k, v, attn_mask=pad_keep.view((rows,) + (1,) * (k.ndim - 3) + (1, n_max)), **kw)


def bool_twin(sent: torch.Tensor, twin: torch.Tensor | None, mask) -> torch.Tensor | None:
    """The boolean mask equal to ``mask`` where ``mask`` is ``sent`` (an additive 0 / −inf mask a door
    handed a module) or a view of it (a slice, an expand) that reaches SDPA; None where it is not.

    ``twin`` is ``sent``'s boolean equivalent (True = attend), of the same shape, both contiguous: the
    same strides and offset over ``twin`` give the same view of it."""
    if (twin is None or not isinstance(mask, torch.Tensor) or mask.dtype != sent.dtype
            or mask.device != sent.device or twin.shape != sent.shape
            or not (sent.is_contiguous() and twin.is_contiguous())
            or mask.untyped_storage().data_ptr() != sent.untyped_storage().data_ptr()):
        return None
    return twin.as_strided(mask.shape, mask.stride(), mask.storage_offset() - sent.storage_offset())


def flex_refusal(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, call: dict, model_mask: bool) -> str | None:
    """Why flex_attention cannot take this SDPA call as maskattn runs it (None: it can)."""
    if model_mask:
        return "the model's own attn_mask / is_causal (flex here carries only the key mask)"
    if call.get("dropout_p"):
        return f"dropout_p={call['dropout_p']} (flex_attention has no dropout)"
    if not (q.ndim == k.ndim == v.ndim and q.ndim in (3, 4)):
        return f"query / key / value of {q.ndim} / {k.ndim} / {v.ndim} dims (flex takes (rows, [heads,] L, D))"
    if q.shape[0] != k.shape[0] or k.shape[0] != v.shape[0]:
        return f"batch rows {q.shape[0]} / {k.shape[0]} / {v.shape[0]} (broadcast batches)"
    if q.ndim == 4 and q.shape[1] != k.shape[1] and not call.get("enable_gqa"):
        return f"{q.shape[1]} query heads over {k.shape[1]} key heads without enable_gqa (broadcast heads)"
    if q.device.type == "cpu" and torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad):
        return "gradients on the CPU (flex_attention has no CPU backward)"
    return None


def flex_block_mask(keep: torch.Tensor, q_len: int):
    """The flex ``BlockMask`` of a key keep-mask ``keep`` (rows, N) bool (True = attend) for ``q_len`` queries.

    The mask does not depend on the query, so each key block is classified once from ``keep`` (full:
    every key kept; partial: some; empty: none, skipped) and the classification is repeated for every
    query block; a last query block shorter than the block size marks its blocks partial, as
    ``create_block_mask`` does. Costs O(rows · N), never the (rows, L, N) dense mask that
    ``create_block_mask`` materialises. The mask_mod reads ``keep`` itself, so partial blocks are exact."""
    from torch.nn.attention.flex_attention import BlockMask

    rows, n = keep.shape
    n_kv, n_q = -(-n // FLEX_BLOCK), -(-q_len // FLEX_BLOCK)
    padded = torch.zeros(rows, n_kv * FLEX_BLOCK, dtype=torch.bool, device=keep.device)
    padded[:, :n] = keep
    count = padded.view(rows, n_kv, FLEX_BLOCK).sum(-1)
    full = (count == FLEX_BLOCK).view(rows, 1, 1, n_kv).expand(rows, 1, n_q, n_kv).clone()
    partial = ((count > 0) & (count < FLEX_BLOCK)).view(rows, 1, 1, n_kv).expand(rows, 1, n_q, n_kv).clone()
    if q_len % FLEX_BLOCK:
        partial[:, :, -1] |= full[:, :, -1]
        full[:, :, -1] = False

    def ordered(dense):
        dense = dense.to(torch.int32)
        return dense.sum(-1).to(torch.int32), torch.argsort(dense, dim=-1, descending=True, stable=True).to(torch.int32)

    def keep_key(b, h, q_idx, kv_idx):
        return keep[b, kv_idx]

    return BlockMask.from_kv_blocks(*ordered(partial), *ordered(full), BLOCK_SIZE=FLEX_BLOCK, mask_mod=keep_key,
                                    seq_lengths=(q_len, n))


# ---- compiled flex: an explicit shape policy and a refusal, never dynamo's silent fallback --------------------
# Policy: static shapes (``dynamic=False``): the fused kernel is specialised to each call signature ``flex_key``
# (dtype, q / k / v shapes, autocast, GQA, grad), compiled once per signature; a block uses a handful (frame rows,
# the global row, one per layout). Dynamo keeps ``recompile_limit`` graphs of one function and past that runs it
# eagerly — the unfused path that materialises every score — without a word. So the signatures are counted here and
# the one past the limit is refused (``MaskAttnError``) before it is compiled, and every compiled call runs with
# ``fail_on_recompile_limit_hit``, so a recompile dynamo makes that this count did not foresee raises too.
COMPILED_ON = ("cuda",)  # device types where flex runs compiled (the CPU runs torch's eager implementation)
FLEX_DYNAMIC = False
_COMPILED: dict = {}  # device type -> the one compiled flex_attention
_SIGNATURES: dict = {}  # device type -> the call signatures compiled so far (in order)
_compiler = torch.compile  # (a name of this module's own, so a test can record the compile without running it)


def flex_key(q, k, v, *, scale=None, enable_gqa=False) -> tuple:
    """The call signature one static-shape graph of compiled flex serves."""
    ac = torch.is_autocast_enabled(q.device.type)
    return (q.dtype, tuple(q.shape), tuple(k.shape), tuple(v.shape), k.dtype, v.dtype,
            (ac, torch.get_autocast_dtype(q.device.type) if ac else None), bool(enable_gqa), scale is None,
            torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad))


def recompile_limit() -> int:
    cfg = torch._dynamo.config
    return int(getattr(cfg, "recompile_limit", None) or getattr(cfg, "cache_size_limit", 8))


def flex_compiles(device_type: str = "cuda") -> int:
    """How many call signatures compiled flex has been compiled for in this process (the GPU benchmark reports it)."""
    return len(_SIGNATURES.get(device_type, ()))


def _flex_function(device_type: str, key: tuple | None = None, where: str = "attention"):
    from torch.nn.attention import flex_attention as fa

    if device_type not in COMPILED_ON:
        return fa.flex_attention  # looked up per call: the eager (unfused) implementation
    seen = _SIGNATURES.setdefault(device_type, [])
    if key is not None and key not in seen:
        if len(seen) >= recompile_limit():
            raise MaskAttnError(
                f"{where}: compiled flex_attention to stay compiled (one static-shape graph per call signature, "
                f"at most torch._dynamo.config.recompile_limit = {recompile_limit()} in a process)",
                got=f"signature #{len(seen) + 1} (dtype {key[0]}, query {key[1]}, keys {key[2]}); dynamo would run it "
                    "unfused, materialising every attention score",
                fix='pass backend="auto" (or "bias"), or raise torch._dynamo.config.recompile_limit')
        seen.append(key)
    if device_type not in _COMPILED:
        _COMPILED[device_type] = _compiler(fa.flex_attention, dynamic=FLEX_DYNAMIC)
    return _COMPILED[device_type]


def flex_sdpa(q, k, v, block_mask, *, scale=None, enable_gqa=False, where: str = "attention"):
    """flex_attention of q, k, v (rows, [heads,] L, D) under ``block_mask``; torch's own refusal of the call
    (a head dim or dtype its kernel does not take) becomes a ``MaskAttnError`` naming ``backend="auto"``."""
    three = q.ndim == 3
    if three:
        q, k, v = q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1)
    device_type = q.device.type
    fn = _flex_function(device_type, flex_key(q, k, v, scale=scale, enable_gqa=enable_gqa), where)
    try:
        if device_type in COMPILED_ON:
            with torch._dynamo.config.patch(fail_on_recompile_limit_hit=True):
                out = fn(q, k, v, block_mask=block_mask, scale=scale, enable_gqa=bool(enable_gqa))
        else:
            out = fn(q, k, v, block_mask=block_mask, scale=scale, enable_gqa=bool(enable_gqa))
    except torch.OutOfMemoryError:
        raise
    except torch._dynamo.exc.FailOnRecompileLimitHit as err:
        raise MaskAttnError(f"{where}: compiled flex_attention to stay compiled",
                            got=f"dynamo hit its recompile limit ({str(err).splitlines()[0][:200]}); it would have run "
                                "the call unfused",
                            fix='pass backend="auto" (or "bias"), or raise torch._dynamo.config.recompile_limit') from err
    except (RuntimeError, ValueError, NotImplementedError, AssertionError) as err:
        raise MaskAttnError(f"{where}: an attention call flex_attention can run",
                            got=f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:300],
                            fix='pass backend="auto" (or "bias")') from err
    return out.squeeze(1) if three else out
