"""Ctrl-C (SIGINT) and SIGTERM on the command line: one line, exit status 130, nothing half-written.

``main`` runs every command inside ``handled()``: SIGTERM is turned into the ``KeyboardInterrupt`` that
Ctrl-C raises, so both unwind the same way (every writer in ``maskattn.atomic`` removes its temporary
file; ``segment`` and ``reconstruct`` keep what they saved so far). The command then ends with one line
on stderr instead of a traceback, saying how far it got and what a rerun does::

    maskattn segment: interrupted after frame 20 of 40; the same command continues where it stopped
    maskattn reconstruct: interrupted after chunk 2 of 5; the same command continues where it stopped
    maskattn eval: interrupted; nothing half-written was left, the same command starts it again

Long loops report their progress with ``note(unit, done, total)``; a command whose rerun continues calls
``resumable()``.

    >>> note("chunk", 2, 5); resumable(); message("reconstruct")
    'maskattn reconstruct: interrupted after chunk 2 of 5; the same command continues where it stopped'
    >>> reset(); message("eval")
    'maskattn eval: interrupted; nothing half-written was left, the same command starts it again'
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

__all__ = ["handled", "note", "resumable", "message", "reset", "EXIT_CODE"]

EXIT_CODE = 130  # 128 + SIGINT, as a shell reports a Ctrl-C'd command

_state: dict = {}


def reset() -> None:
    _state.clear()


def note(unit: str, done: int, total: int) -> None:
    """``done`` of ``total`` ``unit``s are finished and kept (for the interrupt line)."""
    _state["progress"] = (unit, int(done), int(total))


def resumable() -> None:
    """This command's rerun continues from what it kept (``segment`` with SAM2, ``reconstruct``)."""
    _state["resumable"] = True


def message(command: str) -> str:
    progress = _state.get("progress")
    where = f" after {progress[0]} {progress[1]} of {progress[2]}" if progress else ""
    if _state.get("resumable"):
        return f"maskattn {command}: interrupted{where}; the same command continues where it stopped"
    return f"maskattn {command}: interrupted{where}; nothing half-written was left, the same command starts it again"


def _on_term(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextmanager
def handled():
    """SIGTERM raises ``KeyboardInterrupt`` while open (in the main thread; elsewhere nothing changes)."""
    reset()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGTERM, _on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)
