"""Mode-free replay: an attention module's ``F.scaled_dot_product_attention`` calls masked without the watcher.

A replayed forward (``session``: the key ids read back from the recorded forward of its input geometry) leaves
the watcher's mode outside attention modules. Inside one, the mode is needed only to see its attention calls.
Where the recorded forward showed that every attention call of a visit of an attention module reached maskattn
through the attribute ``torch.nn.functional.scaled_dot_product_attention`` (the module looked it up as
``F.scaled_dot_product_attention`` when it called it), the replayed visit runs without the mode: while the
module's forward runs, that attribute holds ``door``, a thin wrapper that hands each call to the session
(``MaskSession.sdpa``, with the per-call checks of rows and keys against the recording that the watcher's
calls get). The module's post-hook then checks that the door masked as many calls as the recorded visit made;
fewer (the module took another path: a name bound at import, ``torch._C._nn.…``, a softmax) is refused, never
returned unmasked.

Each visit pushes a ``Visit`` on this thread's stack and pops it when the module returns:

- ``LEARN`` (a recorded forward): the mode sees every call; ``door`` marks the calls it makes (``DOOR_TLS.within``)
  so that the watcher counts them as come through the attribute (``_Call.through``);
- ``FREE`` (a replayed visit the recording found eligible): ``door`` routes the call to the session itself; a
  user's own replacement of the attribute is run under the watcher, as a followed visit would run it;
- ``PASS``: any other visit (the mode sees its calls; ``door`` passes them to the object it replaced).

A visit is replayed FREE only where its recorded visit made at least one call, all through the door, with no other
attention module run inside it, and the module masks by interception (not by a mask keyword); and only while this
is the thread's one open block, no other attention module is open, no other torch-function mode is active (none is
learned under one either: such a mode may compare the functions it sees with the attribute) and ``heads=`` is off.
What a FREE visit cannot see is a call *added* by another way while the recorded ones still come through the door
(the same trust a replay puts in the model's Python path outside attention modules): ``replay=False`` for a model
whose path inside an attention module changes between forwards of one input geometry.

The attribute is one per process: it holds ``door`` while any visit that installed it runs (a count, under a
lock) and gets back exactly the object that was there before when the last one returns. ``door`` routes the
calls of the thread whose visit is running only; other threads pass straight through to that object.
"""

from __future__ import annotations

import functools
import threading

import torch
import torch.nn.functional as F

from maskattn.masking import watch

LEARN, FREE, PASS = "learn", "free", "pass"
_BUILTIN = torch._C._nn.scaled_dot_product_attention
_TLS = watch.DOOR_TLS  # .stack: [Visit] innermost last; .within: door calls being made (LEARN); .prior: inside it
_LOCK = threading.Lock()
_INSTALLED = {"users": 0, "prior": _BUILTIN}


class Visit:
    """One running forward of an attention module of a recorded or replayed forward."""

    __slots__ = ("session", "module", "site", "record", "kind", "expected", "index", "nested", "installed")

    def __init__(self, session, module, site, record, kind, expected=None, index=None):
        self.session, self.module, self.site, self.record = session, module, site, record
        self.kind, self.expected, self.index = kind, expected, index
        self.nested = False  # another attention module ran inside this one's forward
        self.installed = False  # push put the door on the attribute (or counted one more user of it)


@functools.wraps(_BUILTIN)
def door(*args, **kwargs):
    prior = _INSTALLED["prior"]
    if prior is not _BUILTIN and getattr(_TLS, "prior", 0):
        return _BUILTIN(*args, **kwargs)  # the door again from inside the replacement it runs (one that wrapped it)
    stack = getattr(_TLS, "stack", None)
    visit = stack[-1] if stack else None
    if visit is None or visit.kind is PASS:
        return _call_prior(prior, args, kwargs)
    if visit.kind is LEARN:
        _TLS.within = getattr(_TLS, "within", 0) + 1
        try:
            return _call_prior(prior, args, kwargs)
        finally:
            _TLS.within -= 1
    if prior is not _BUILTIN:  # a user's own replacement: the watcher sees what it calls, as in a followed visit
        watch.resume()
        try:
            return _call_prior(prior, args, kwargs)
        finally:
            watch.suspend()
    call = dict(zip(watch.SDPA_ARGS, args))
    call.update(kwargs)
    visit.record.seen += 1
    return visit.session.sdpa(visit.site, _BUILTIN, call, visit.record)


def _call_prior(prior, args, kwargs):
    if prior is _BUILTIN:
        return prior(*args, **kwargs)
    _TLS.prior = getattr(_TLS, "prior", 0) + 1
    try:
        return prior(*args, **kwargs)
    finally:
        _TLS.prior -= 1


def _install() -> bool:
    """Put ``door`` on the attribute (or count one more user of it); False where another object replaced it
    while a visit held it (that visit then keeps the mode)."""
    with _LOCK:
        current = F.scaled_dot_product_attention
        if current is not door:
            if _INSTALLED["users"]:
                return False
            _INSTALLED["prior"] = current
            F.scaled_dot_product_attention = door
        _INSTALLED["users"] += 1
        return True


def _uninstall() -> None:
    with _LOCK:
        _INSTALLED["users"] -= 1
        if _INSTALLED["users"] == 0 and F.scaled_dot_product_attention is door:
            F.scaled_dot_product_attention = _INSTALLED["prior"]


def push(visit: Visit) -> Visit:
    """Open ``visit`` on this thread (installing the door for LEARN and FREE); a FREE visit the door cannot be
    installed for falls back to PASS (the caller then keeps the mode)."""
    stack = getattr(_TLS, "stack", None)
    if stack is None:
        stack = _TLS.stack = []
    for outer in stack:  # an attention module run inside another one's forward: neither is replayed mode-free
        outer.nested = True
    if visit.kind is not PASS:
        visit.installed = _install()
        if not visit.installed and visit.kind is FREE:
            visit.kind = PASS
    stack.append(visit)
    return visit


def pop(session, module) -> Visit | None:
    """Close the visit ``session`` opened for ``module`` (and any left open inside it); None if there is none."""
    stack = getattr(_TLS, "stack", None)
    if not stack:
        return None
    top = stack[-1]
    if top.module is module and top.session is session:  # the usual case: the innermost visit closes
        stack.pop()
        if top.installed:
            _uninstall()
        return top
    if not any(v.module is module and v.session is session for v in stack):
        return None
    while True:
        visit = stack.pop()
        if visit.installed:  # off the stack: never uninstalled twice
            _uninstall()
        if visit.module is module and visit.session is session:
            return visit


def drop(session) -> None:
    """Close every visit of ``session`` on this thread (a block left while a forward was cut short)."""
    stack = getattr(_TLS, "stack", None) or []
    for visit in [v for v in stack if v.session is session]:
        stack.remove(visit)
        if visit.installed:
            _uninstall()


def free_now() -> bool:
    """Whether a replayed visit may leave the mode off now: no attention module open in this thread."""
    return not getattr(_TLS, "stack", None)
