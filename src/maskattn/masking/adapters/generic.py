"""Fallback adapter for any other PyTorch transformer: attention found by behaviour, layouts established per call.

A site is any module that is ``nn.MultiheadAttention`` (masked through its ``key_padding_mask``), whose
``forward`` calls ``scaled_dot_product_attention``, or whose class name says attention — the innermost
of nested candidates. Attention computed anywhere else (a ``TokenMixer`` with a hand-written softmax)
is found when it runs and masked from then on. Roles and layouts are decided per call: rows = B·S is
frame attention, rows = B global; where the special tokens sit is established by following the patch
tokens from the patch embedding (``maskattn.masking.provenance``), never assumed; a call that cannot
be placed raises ``LayoutError`` with the candidates and the ``layout=`` fix.
"""

from __future__ import annotations

from torch import nn

from maskattn.masking.adapters.base import ModelPlan, Site

_FAST_PATH_LAYERS = (nn.TransformerEncoderLayer, nn.TransformerDecoderLayer, nn.TransformerEncoder)


def _calls_sdpa(module) -> bool:
    code = getattr(getattr(type(module), "forward", None), "__code__", None)
    return code is not None and "scaled_dot_product_attention" in code.co_names


def attention_modules(model) -> list[tuple[str, object]]:
    """(name, module) of the innermost modules that are attention: MHA, a forward calling SDPA, or named so."""
    found = [(n, m) for n, m in model.named_modules()
             if isinstance(m, nn.MultiheadAttention) or _calls_sdpa(m) or "attention" in type(m).__name__.lower()]
    names = [n for n, _ in found]
    return [(n, m) for n, m in found
            if isinstance(m, nn.MultiheadAttention) or not any(o.startswith(n + ".") if n else o for o in names if o != n)]


def matches(model) -> bool:
    return True


def sites_of(model, prefix: str = "") -> list[Site]:
    def found(m):
        return "type" if isinstance(m, nn.MultiheadAttention) else "code" if _calls_sdpa(m) else "name"

    return [Site(prefix + n if n else prefix.rstrip(".") or n, m, "auto",
                 "key_padding_mask" if isinstance(m, nn.MultiheadAttention) else "intercept", found=found(m))
            for n, m in attention_modules(model)]


def fast_path_layers(model) -> list:
    """PyTorch's transformer layers in ``model``, whose fused fast path skips SDPA: hooked so the block can open them."""
    return [m for m in model.modules() if isinstance(m, _FAST_PATH_LAYERS)]


def plan(model) -> ModelPlan:
    return ModelPlan("generic", sites_of(model), None, entries=fast_path_layers(model))
