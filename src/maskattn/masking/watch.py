"""The one ``TorchFunctionMode`` a thread runs while a masked model's forward is running.

It is entered when the first block of the thread opens and left when the last one closes, so it
sees attention however the model is called (``model(x)``, ``model.forward_features(x)``,
``model.infer(views)``) and wherever it runs, also outside any module an adapter named. It sees every ``scaled_dot_product_attention`` call however the model refers to it
(``F.…``, a name imported from ``torch.nn.functional``, ``torch._C._nn.…``) and every softmax, and
sends each to the session and attention module it belongs to: the innermost masked module running
in this thread, or — for attention computed where no adapter pointed — the innermost module whose
``forward`` is on the Python stack, which the session then adopts (attention found by behaviour,
not by class name). Every other op runs untouched; while a session needs to establish where patch
tokens sit, the op's output is handed to ``provenance.follow``.

On a *replayed* forward (``session``: the key ids read back from the recorded forward of the same input
geometry) the mode is left outside attention modules (``suspend`` / ``resume``), and also inside an attention
module whose recorded visit made all its attention calls through the attribute
``torch.nn.functional.scaled_dot_product_attention``: while such a module runs, that one attribute holds
``sdpa_door.door``, which hands this thread's calls to the session and lets other threads' calls through; the
module's post-hook refuses a visit whose door saw fewer calls than recorded (``sdpa_door``). That attribute is
the only thing patched, and only while an attention module of a forward that can be replayed runs (none while
another torch-function mode is active): a user's own replacement of ``F.scaled_dot_product_attention`` keeps
running inside a block and is the installed object again after each module; code that compares a function with
the attribute inside such a module sees the door.
"""

from __future__ import annotations

import sys
import threading

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode, _get_current_function_mode

from maskattn.masking import origins, provenance, state

SDPA_FUNCS = {F.scaled_dot_product_attention, torch._C._nn.scaled_dot_product_attention}
SOFTMAX_FUNCS = {torch.softmax, torch.Tensor.softmax, F.softmax, torch.special.softmax}
SDPA_ARGS = ("query", "key", "value", "attn_mask", "dropout_p", "is_causal", "scale", "enable_gqa")

_TLS = threading.local()  # .depth, .mode
DOOR_TLS = threading.local()  # sdpa_door's: .stack of visits, .within (> 0: a call made through the attribute door)
_ORIGINS_TLS, _PROVENANCE_TLS = origins._TLS, provenance._TLS


class Watcher(TorchFunctionMode):
    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in SDPA_FUNCS:
            call = dict(zip(SDPA_ARGS, args))
            call.update(kwargs)
            query, key, value = call.get("query"), call.get("key"), call.get("value")
            where = _locate()
            if where is None:
                out = func(**call)
            else:
                session, site, record = where
                record.seen += 1
                if getattr(DOOR_TLS, "within", 0):  # it came in through F.scaled_dot_product_attention
                    record.through += 1
                out = session.sdpa(site, func, call, record)
            if origins.active():  # each query keeps its identity through attention
                origins.mark_output(out, query, inputs=(key, value))
            return out
        if func in SOFTMAX_FUNCS:
            where = _locate(softmax=(args, kwargs))
            if where is None:
                out = func(*args, **kwargs)
                if origins.active():
                    origins.follow(func, args, kwargs, out)  # a softmax over no patch key (or mixing: marked so)
                return out
            session, site, record = where
            record.seen += 1
            if getattr(DOOR_TLS, "within", 0):
                record.through += 1
            out = session.softmax(site, func, args, kwargs, record)
            if origins.active():
                x = args[0] if args else kwargs.get("input")
                if session.last_masked(site):
                    origins.mark_weights(out, x)
                else:
                    origins.follow(func, args, kwargs, out)
            return out
        out = func(*args, **kwargs)
        if getattr(_PROVENANCE_TLS, "on", False):  # provenance.active(), read without a call: this runs per op
            provenance.follow(func, args, kwargs, out)
        if getattr(_ORIGINS_TLS, "on", False):  # origins.active()
            if func is F.multi_head_attention_forward and isinstance(out, tuple):
                origins.mark_output(out[0], args[0] if args else kwargs.get("query"), inputs=args[1:3])
            else:
                origins.follow(func, args, kwargs, out)
        return out


def _locate(softmax=None):
    """(session, site, call record) of the attention call being made now, or None (not attention we mask)."""
    running = state.running()
    if running:
        return running[-1]
    frame = sys._getframe(2)
    while frame is not None:
        me = frame.f_locals.get("self") if frame.f_code.co_name == "forward" else None
        if isinstance(me, torch.nn.Module):
            session = state.owner_of(me)
            if session is not None:
                return session.adopt(me, frame, softmax)
        frame = frame.f_back
    return None


def enter() -> None:
    depth = getattr(_TLS, "depth", 0)
    if depth == 0:
        provenance.reset()
        origins.reset()
        _TLS.mode = Watcher()
        _TLS.mode.__enter__()
    _TLS.depth = depth + 1


def exit() -> None:
    depth = getattr(_TLS, "depth", 0)
    if depth <= 0:
        return
    _TLS.depth = depth - 1
    if depth == 1:
        mode, _TLS.mode = _TLS.mode, None
        provenance.reset()
        origins.retire()
        origins.reset()
        if mode is not None:
            mode.__exit__(None, None, None)




def suspend() -> bool:
    """Leave the mode for a stretch of a forward that holds no attention call (a replayed forward outside its
    attention modules): ops there pay nothing. Only when the mode is the innermost one; returns whether it left."""
    mode = getattr(_TLS, "mode", None)
    if mode is None or getattr(_TLS, "suspended", False):
        return False
    if _get_current_function_mode() is not mode:
        return False  # another mode was entered inside ours: leave both as they are
    mode.__exit__(None, None, None)
    _TLS.suspended = True
    return True


def resume() -> None:
    """Enter the mode again after ``suspend``."""
    if getattr(_TLS, "suspended", False):
        _TLS.suspended = False
        _TLS.mode.__enter__()
