"""A cheaper interception door for attention that calls ``F.scaled_dot_product_attention`` by attribute.

A ``TorchFunctionMode`` sees every SDPA call however it is referenced, but it costs ≈1 µs for *every*
torch op while the attention module runs. Most attention code (timm, VGGT, UniCeption, the stand-in)
calls ``F.scaled_dot_product_attention`` on the ``torch.nn.functional`` module itself. A module whose
``forward`` can do that (its code object loads ``scaled_dot_product_attention`` as an attribute of a global
bound to ``torch.nn.functional``) runs its first masked call under the full mode; if that call used SDPA
and no softmax, later calls take this door instead: while any block is open, maskattn swaps that attribute
for a dispatcher that masks only the calls of the attention module the current thread is running inside a
block, and passes every other call straight through. The attribute is put back when the last block closes.
If a fast call sees no SDPA (say the module switched to its hand-written branch), the session re-runs
that forward under the full mode and keeps the mode for that module: never unmasked.
"""

from __future__ import annotations

import threading
import types

import torch.nn.functional as F

__all__ = ["uses_functional_sdpa", "acquire", "release", "push", "pop", "clear"]

_LOCK = threading.Lock()
_USERS = 0
_ORIGINAL = F.scaled_dot_product_attention
_TLS = threading.local()  # .stack: [(session, site, counter)] of the attention modules running in this thread


class Counter:
    __slots__ = ("seen",)

    def __init__(self):
        self.seen = 0


def uses_functional_sdpa(module) -> bool:
    """Whether ``type(module).forward`` calls SDPA as ``<torch.nn.functional>.scaled_dot_product_attention``."""
    fn = getattr(type(module), "forward", None)
    code = getattr(fn, "__code__", None)
    if code is None or "scaled_dot_product_attention" not in code.co_names:
        return False
    g = fn.__globals__
    return any(isinstance(g.get(name), types.ModuleType) and g.get(name) is F for name in code.co_names)


def _dispatch(*args, **kwargs):
    stack = getattr(_TLS, "stack", None)
    if not stack:
        return _ORIGINAL(*args, **kwargs)
    session, site, counter = stack[-1]
    counter.seen += 1
    from maskattn.masking.intercept import _SDPA_ARGS

    call = dict(zip(_SDPA_ARGS, args))
    call.update(kwargs)
    stack.pop()  # the masked call itself must not be intercepted again (e.g. inside a nested module)
    try:
        return session._sdpa(site, _ORIGINAL, call)
    finally:
        stack.append((session, site, counter))


def acquire() -> None:
    global _USERS
    with _LOCK:
        if _USERS == 0:
            F.scaled_dot_product_attention = _dispatch
        _USERS += 1


def release() -> None:
    global _USERS
    with _LOCK:
        _USERS -= 1
        if _USERS == 0:
            F.scaled_dot_product_attention = _ORIGINAL


def push(session, site) -> Counter:
    if not hasattr(_TLS, "stack"):
        _TLS.stack = []
    counter = Counter()
    _TLS.stack.append((session, site, counter))
    return counter


def pop(session, site) -> Counter | None:
    stack = getattr(_TLS, "stack", [])
    if stack and stack[-1][0] is session and stack[-1][1] is site:
        return stack.pop()[2]
    return None


def clear(session) -> None:
    """Drop this thread's entries of ``session`` (after an exception skipped a post-hook)."""
    stack = getattr(_TLS, "stack", [])
    stack[:] = [e for e in stack if e[0] is not session]
