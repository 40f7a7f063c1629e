"""Building a model from local files with the network closed: ``offline(what, hub={...})``.

Inside the block:

- every network attempt of this process (the audit events ``socket.connect``, ``socket.getaddrinfo``,
  ``socket.gethostbyname``, ``urllib.Request`` …, from any thread) fails with ``OSError`` and is recorded;
- ``torch.hub.load`` runs only the hub code named in ``hub`` (``{"owner/name": local checkout}``), from that
  checkout (``source="local"``), with ``pretrained=False`` — the weights come from the checkpoint — and any
  other hub load is refused before its code runs; ``torch.hub``'s downloads are refused too.

Leaving the block with any attempt recorded — even one the upstream code caught and retried from a cache —
raises ``MaskAttnError`` naming the first, so a build that tried the network never returns a model.

Example::

    >>> import urllib.request
    >>> try:
    ...     with offline("a toy"):
    ...         urllib.request.urlopen("https://github.com")
    ... except MaskAttnError as err:
    ...     print(err.got.split(" (first")[0])
    1 attempt to reach the network or hub code
"""

from __future__ import annotations

import contextlib
import sys

from maskattn.errors import MaskAttnError

__all__ = ["offline", "NETWORK_EVENTS"]

NETWORK_EVENTS = frozenset({"socket.connect", "socket.getaddrinfo", "socket.gethostbyname", "socket.gethostbyaddr",
                            "socket.sendto", "socket.sendmsg",
                            "urllib.Request", "http.client.connect", "ftplib.connect", "smtplib.connect"})
_OPEN: list[list[str]] = []  # one list of attempts per open block (process-wide: threads included)
_installed = False


class NetworkRefused(OSError):
    """What a network call inside ``offline`` raises (an ``OSError``, so upstream's offline paths run)."""


def _local_socket(event: str, args) -> bool:
    """A connect / send on an AF_UNIX socket: this machine's IPC, not the network."""
    import socket

    sock = args[0] if event.startswith("socket.") and event != "socket.getaddrinfo" and args else None
    return getattr(sock, "family", None) == getattr(socket, "AF_UNIX", object())


def _hook(event: str, args) -> None:
    if _OPEN and event in NETWORK_EVENTS and not _local_socket(event, args):
        text = f"{event} {args!r}"[:160]
        for seen in _OPEN:
            seen.append(text)
        raise NetworkRefused(f"network closed while a model is built from local files ({text})")


def _install() -> None:
    global _installed
    if not _installed:  # an audit hook cannot be removed: one, idle outside the blocks (one list check per event)
        sys.addaudithook(_hook)
        _installed = True


def _hub_patches(hub: dict[str, str], seen: list[str]):
    import torch.hub

    real = torch.hub.load

    def load(repo_or_dir, model, *args, source="github", **kwargs):
        repo = str(repo_or_dir).split(":")[0]
        if source != "github" or repo not in hub:
            seen.append(f"torch.hub.load({repo_or_dir!r}, {model!r}, source={source!r})")
            raise MaskAttnError(f"hub code only from the local checkouts of {sorted(hub) or 'no repository'}",
                                got=f"torch.hub.load({repo_or_dir!r}, {model!r})",
                                fix="use a configuration whose code is installed here (see docs/MODELS.md)")
        for key in ("force_reload", "trust_repo", "skip_validation", "verbose"):
            kwargs.pop(key, None)
        kwargs["pretrained"] = False  # every tensor comes from the checkpoint (load_weights checks them all)
        return real(hub[repo], model, *args, source="local", **kwargs)

    def refused(name):
        def call(url, *args, **kwargs):
            seen.append(f"torch.hub.{name}({str(url)[:100]!r})")
            raise NetworkRefused(f"torch.hub.{name} while a model is built from local files")
        return call

    return {(torch.hub, "load"): load,
            (torch.hub, "load_state_dict_from_url"): refused("load_state_dict_from_url"),
            (torch.hub, "download_url_to_file"): refused("download_url_to_file")}


@contextlib.contextmanager
def offline(what: str, hub: dict[str, str] | None = None, fix: str | None = None):
    """The network closed and hub code limited to ``hub`` while ``what`` is built (see the module docstring)."""
    _install()
    seen: list[str] = []
    patches = _hub_patches(dict(hub or {}), seen)
    saved = {key: getattr(*key) for key in patches}
    _OPEN.append(seen)
    failed = None
    try:
        for (mod, name), value in patches.items():
            setattr(mod, name, value)
        try:
            yield
        except BaseException as err:  # noqa: BLE001 - re-raised below, as ours when the network was tried
            failed = err
    finally:
        _OPEN.remove(seen)
        for (mod, name), value in saved.items():
            setattr(mod, name, value)
    if seen:
        raise MaskAttnError(f"{what} built offline from the local files alone",
                            got=f"{len(seen)} attempt{'s' if len(seen) > 1 else ''} to reach the network or hub code "
                                f"(first: {seen[0]})",
                            fix=fix or "a configuration that fetches no code or weights (see docs/MODELS.md)") \
            from failed
    if failed is not None:
        raise failed
