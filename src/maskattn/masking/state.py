"""Per-thread state shared by every open ``mask_dynamic`` block: the open sessions and the running attention calls.

Each thread has its own stack of open sessions (innermost last) and its own stack of the masked
modules whose forward is running (innermost last), so blocks in different threads never see each
other, and inside one thread the innermost block that covers a module wins.
"""

from __future__ import annotations

import threading

_TLS = threading.local()


def sessions() -> list:
    """The open sessions of this thread, innermost last."""
    if not hasattr(_TLS, "sessions"):
        _TLS.sessions = []
    return _TLS.sessions


def running() -> list:
    """[(session, site, call)] of the masked attention modules running in this thread, innermost last."""
    if not hasattr(_TLS, "running"):
        _TLS.running = []
    return _TLS.running


def owner_of(module) -> object | None:
    """The innermost open session of this thread whose model contains ``module``."""
    for session in reversed(sessions()):
        if session.contains(module):
            return session
    return None
