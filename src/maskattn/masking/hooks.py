"""One forward pre-hook and one forward post-hook per module, shared by every open block, added and removed under a lock.

Blocks in several threads on one shared model must not add and remove hooks on the same modules
while another thread is inside a forward (PyTorch reads a module's hook dictionaries more than once
per call, so a hook removed in between is called with the wrong arguments). So a module gets its
two hooks when the first block that needs it opens and loses them when the last one closes; in
between, blocks only change a count. The hooks themselves do nothing unless the calling thread has
an open block that covers the module (``state.owner_of``); they tolerate being called in either of
PyTorch's hook signatures. Copying a hooked model (``copy.deepcopy``, pickling) inside a block is
refused: the copy would keep the hooks for good.
"""

from __future__ import annotations

import threading

from maskattn.errors import MaskAttnError
from maskattn.masking import state

_LOCK = threading.Lock()
_ATTACHED: dict[int, list] = {}  # id(module) -> [users, pre handle, post handle]


class _Hook:
    """A picklable-refusing callable (copying a model inside a block would copy the hooks for good)."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)

    def __deepcopy__(self, memo):
        raise MaskAttnError("the model copied outside a mask_dynamic block",
                            got="copy.deepcopy (or pickling) of a model whose forward is hooked by an open block",
                            fix="copy or save the model before entering the block or after leaving it")

    def __reduce__(self):
        self.__deepcopy__(None)


def _pre(module, args, kwargs=None):
    if not state.sessions():
        return None
    session = state.owner_of(module)
    if session is None:
        return None
    new = session.before(module, args, kwargs if kwargs is not None else {})
    if new is not None and kwargs is None:  # called without kwargs (a racing removal): nothing to change
        return None
    return new


def _post(module, args, *rest):
    if not state.sessions():
        return None
    kwargs, output = rest if len(rest) == 2 else ({}, rest[0])
    session = state.owner_of(module)
    if session is not None:
        session.after(module, args, kwargs, output)
    return None


def attach(module) -> None:
    with _LOCK:
        slot = _ATTACHED.get(id(module))
        if slot is None:
            pre = module.register_forward_pre_hook(_Hook(_pre), with_kwargs=True)
            post = module.register_forward_hook(_Hook(_post), with_kwargs=True, always_call=True)
            _ATTACHED[id(module)] = [1, pre, post]
        else:
            slot[0] += 1


def detach(module) -> None:
    with _LOCK:
        slot = _ATTACHED.get(id(module))
        if slot is None:
            return
        slot[0] -= 1
        if slot[0] == 0:
            slot[1].remove()
            slot[2].remove()
            del _ATTACHED[id(module)]
