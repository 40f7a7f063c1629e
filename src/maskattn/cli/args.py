"""What every command shares: progress lines, deprecated spellings, the checks of --out and --fps, JSON inputs."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from maskattn.errors import MaskAttnError

_MAPANYTHING_HUB = "facebook/map-anything"


def _progress(desc):
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return lambda it: tqdm(it, desc=desc, leave=False)


class _Deprecated(argparse.Action):
    """An old spelling kept for one release: stores into the new option's ``dest`` and says so on stderr.

    ``s.add_argument("--frames", dest="num_frames", type=int, action=_Deprecated, new="--num-frames")``"""

    def __init__(self, option_strings, dest, new: str, **kw):
        self.new = new
        kw.setdefault("default", argparse.SUPPRESS)
        kw.setdefault("help", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        _deprecated(parser.prog, option_string, self.new)
        setattr(namespace, self.dest, values)


def _deprecated(prog: str, old: str, new: str) -> None:
    print(f"{prog}: {old} is deprecated and goes in the next release: use {new}", file=sys.stderr)


def _check_out(path, flag: str = "--out", folder: bool = True) -> Path:
    """Refuse an output path that cannot be written, before any work is done."""
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise MaskAttnError(f"{flag} as a folder", got=f"{path}, which is a file", fix=f"give {flag} a new or existing folder")
    parent = path if path.exists() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise MaskAttnError(f"{flag} inside a folder", got=f"{path}: {parent} is a file", fix=f"choose another {flag}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MaskAttnError(f"a writable {flag}", got=f"{parent} is not writable", fix=f"choose another {flag}")
    return path


def _check_fps(fps, flag: str = "--fps") -> None:
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise MaskAttnError(f"{flag} > 0 (frames per second)", got=repr(fps), fix="pass the video's frame rate, e.g. --fps 30")


def _read_json(path, what: str):
    path = Path(path)
    if not path.is_file():
        raise MaskAttnError(f"{what} as a JSON file", got=f"{path} does not exist" if not path.exists() else f"{path} is a folder")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MaskAttnError(f"{what} as valid JSON", got=f"{path}: {err}") from err
