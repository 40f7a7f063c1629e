"""Who made a file, and whether that process is known to be gone: the one rule behind the fusion spill runs
(``maskattn.recon.fusion.runs``) and the run-folder lock (``maskattn.recon.runlock``).

An owner record is one line, ``<host> <pid> <since> <pidns> <boot>`` (``since``: UTC, ISO 8601; ``pidns``: the
pid namespace, as ``/proc/self/ns/pid`` names it; ``boot``: the kernel's boot id). A pid means something only in
its namespace: two containers sharing a volume and a hostname each have their own pid 12. So the owner is known
gone only when there is no readable record at all, when the record names this host and this very boot's pid
namespace and that pid no longer runs, or when it names this host and an earlier boot (every process of it is
gone). Another machine's process, or a process of another pid namespace, cannot be checked from here, so it is
never taken for gone. A record of an older maskattn (``<host> <pid> [<since>]``, no namespace) is read by the
rule of that version: this host's pid, checked here.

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
    pidns: str | None = None
    boot: str | None = None

    def is_me(self) -> bool:
        return self.host == socket.gethostname() and self.pid == os.getpid() and self.pidns in (None, _pidns())

    def __str__(self) -> str:
        return f"pid {self.pid} on host {self.host}" + (f" since {self.since}" if self.since else "")


def _pidns() -> str:
    """This process's pid namespace (``pid:[4026531836]``), or ``-`` where the system does not say."""
    try:
        return os.readlink("/proc/self/ns/pid").replace(" ", "")
    except OSError:
        return "-"


def _boot() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or "-"
    except OSError:
        return "-"


def owner_line() -> str:
    """This process's owner record (one line, newline-terminated)."""
    since = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return f"{socket.gethostname()} {os.getpid()} {since} {_pidns()} {_boot()}\n"


def read_owner(path) -> Owner | None:
    """The owner recorded in ``path``, or None when there is no readable record (missing, empty, cut short)."""
    try:
        parts = Path(path).read_text().split()
        extra = [p if p != "-" else None for p in parts[3:5]] + [None, None]
        return Owner(parts[0], int(parts[1]), parts[2] if len(parts) > 2 else None, extra[0], extra[1])
    except (OSError, ValueError, IndexError, UnicodeDecodeError):
        return None


def owner_gone(owner: Owner | None) -> bool:
    """Whether the process ``owner`` names is known to be gone (module docstring: the shared rule)."""
    if owner is None:
        return True  # no owner recorded: a file this version did not make, or one cut short while made
    if owner.host != socket.gethostname():
        return False  # another machine's (a shared disk): whether it runs cannot be told from here
    if owner.boot is not None and _boot() != "-" and owner.boot != _boot():
        return True  # this host, an earlier boot: every process of it is gone
    if owner.pidns is not None and owner.pidns != _pidns():
        return False  # another pid namespace (a container sharing the volume and the hostname): its pid means nothing here
    try:
        os.kill(owner.pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False  # alive, another user's
    except OverflowError:
        return True  # no such pid can exist
    return False
