"""Outputs never land on inputs: the one check every command makes on its output paths before any work.

An output path may not be an input, contain one, or lie inside one (symbolic links resolved, hard links
of one file recognised), and a run folder's ``--out`` may not lie inside another run folder (its
``chunks/`` included). A refusal names both paths.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> (d / "frames").mkdir()
    >>> try:
    ...     check_apart([("--out", d / "frames" / "seg")], [("--frames", d / "frames")])
    ... except MaskAttnError as err:
    ...     print(err.got.replace(str(d), "D"))
    --out D/frames/seg lies inside --frames D/frames
    >>> check_apart([("--out", d / "seg")], [("--frames", d / "frames")])  # beside it: fine
"""

from __future__ import annotations

import os
from pathlib import Path

from maskattn.errors import MaskAttnError

__all__ = ["check_apart", "check_not_inside_a_run"]


def _real(path) -> Path:
    return Path(os.path.abspath(Path(path).expanduser())).resolve()


def _relation(out: Path, inp: Path) -> str | None:
    if out == inp or (out.exists() and inp.exists() and os.path.samefile(out, inp)):
        return "is"
    if inp.is_relative_to(out):
        return "contains"
    if out.is_relative_to(inp):
        return "lies inside"
    return None


def check_apart(outputs, inputs) -> None:
    """Refuse any output of ``outputs`` (``[(flag, path)]``) that is, contains or lies inside an input of
    ``inputs`` (``[(what, path)]``); entries whose path is None are skipped."""
    ins = [(what, p, _real(p)) for what, p in inputs if p is not None]
    for flag, out in outputs:
        if out is None:
            continue
        real = _real(out)
        for what, given, inp in ins:
            rel = _relation(real, inp)
            if rel is not None:
                raise MaskAttnError(f"{flag} apart from every input it reads (writing there would replace or mix "
                                    "with what is read)", got=f"{flag} {out} {rel} {what} {given}",
                                    fix=f"choose a {flag} outside {given}, e.g. beside it")


def check_not_inside_a_run(out, flag: str = "--out") -> None:
    """Refuse a run folder ``out`` that lies inside another run folder (one holding ``summary.json`` or a
    chunk file, or being written): its files would mix with that run's."""
    from maskattn.recon.runlock import LOCK_NAME

    real = _real(out)
    for parent in real.parents:
        if (parent / "summary.json").is_file() or (parent / "chunks" / "chunk_000.safetensors").exists() \
                or (parent / LOCK_NAME).exists():
            raise MaskAttnError(f"{flag} outside every other run folder", got=f"{flag} {out} lies inside the run "
                                f"folder {parent}", fix=f"choose a {flag} beside {parent}, not inside it")
