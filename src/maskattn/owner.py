"""Who made a file, and whether that process is known to be gone: the one rule behind the fusion spill runs
(``maskattn.recon.fusion.runs``) and the run-folder lock (``maskattn.recon.runlock``).

An owner record is one line, ``<host> <pid> <since>`` (``since``: UTC, ISO 8601). Its owner is known gone
only when the record names a process of this machine that no longer runs, or when there is no readable
record at all; another machine's process (a shared disk) cannot be checked from here, so it is never
taken for gone.

    >>> import os, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "owner"
    >>> _ = p.write_text(owner_line())
    >>> o = read_owner(p)
    >>> o.pid == os.getpid(), o.is_me(), owner_gone(o)
    (True, True, False)
    >>> owner_gone(read_owner(p.with_name("missing")))
    True
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

__all__ = ["Owner", "owner_line", "read_owner", "owner_gone"]


@dataclass(frozen=True)
class Owner:
    """The process an owner record names: ``host``, ``pid`` and, where recorded, ``since`` (ISO 8601 text)."""

    host: str
    pid: int
    since: str | None = None

    def is_me(self) -> bool:
        return self.host == socket.gethostname() and self.pid == os.getpid()

    def __str__(self) -> str:
        return f"pid {self.pid} on host {self.host}" + (f" since {self.since}" if self.since else "")


def owner_line() -> str:
    """This process's owner record (one line, newline-terminated)."""
    since = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return f"{socket.gethostname()} {os.getpid()} {since}\n"


def read_owner(path) -> Owner | None:
    """The owner recorded in ``path``, or None when there is no readable record (missing, empty, cut short)."""
    try:
        parts = Path(path).read_text().split()
        return Owner(parts[0], int(parts[1]), parts[2] if len(parts) > 2 else None)
    except (OSError, ValueError, IndexError, UnicodeDecodeError):
        return None


def owner_gone(owner: Owner | None) -> bool:
    """Whether the process ``owner`` names is known to be gone (module docstring: the shared rule)."""
    if owner is None:
        return True  # no owner recorded: a file this version did not make, or one cut short while made
    if owner.host != socket.gethostname():
        return False  # another machine's (a shared disk): whether it runs cannot be told from here
    try:
        os.kill(owner.pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False  # alive, another user's
    except OverflowError:
        return True  # no such pid can exist
    return False
