"""Third-party chatter held back during a command, counted, and shown with ``--verbose``.

Inside ``quiet()`` three sources of other packages' output are captured at their own layer, never by
redirecting our own output:

- Depth Anything 3's logger (``depth_anything_3.utils.logger``: a ``print`` of ANSI ``[INFO ]`` /
  ``[WARN ]`` lines on stdout, one set per chunk) — its ``Logger.log``; its ``[ERROR]`` lines still print;
- Python ``logging`` records of loggers outside ``maskattn`` below ERROR — a root handler;
- Python warnings (torch's, SAM2's, hydra's, each echoing a source line) — ``warnings.showwarning``.

Our own warnings stay visible in one wording, ``maskattn: warning: <message>`` on stderr, without a source
line: those of a warning class defined in maskattn (``RunWarning``, ``StitchWarning``, …) and those that
maskattn code issues itself. On leaving, when anything was held back, one line on stderr says how much:
``maskattn: 12 lines of third-party output hidden (--verbose shows them)``. ``verbose=True`` changes nothing
(everything prints as it would without maskattn).

Example::

    >>> import warnings
    >>> with quiet() as held:
    ...     warnings.warn_explicit("an upstream remark", FutureWarning, "torch/x.py", 3, module="torch.x")
    >>> held.lines
    ['FutureWarning: an upstream remark (torch/x.py:3)']
"""

from __future__ import annotations

import logging
import re
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["quiet", "bars_hidden", "Held", "VERBOSE_HELP"]

_HOLDING: list = []  # the Held of each open non-verbose quiet() block, innermost last

VERBOSE_HELP = ("show third-party output (DA3's [INFO ] lines, torch / SAM2 warnings, other packages' log "
                "records); without it they are hidden and counted in one line at the end")

_OURS = str(Path(__file__).resolve().parent)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass
class Held:
    """What ``quiet`` held back, one line per message, in order."""

    lines: list = field(default_factory=list)

    def summary(self) -> str | None:
        n = len(self.lines)
        if not n:
            return None
        return f"maskattn: {n} line{'s' if n != 1 else ''} of third-party output hidden (--verbose shows them)"


def _is_ours(category, issuer_file: str | None) -> bool:
    if getattr(category, "__module__", "").split(".")[0] == "maskattn":
        return True
    return bool(issuer_file) and str(Path(issuer_file).resolve()).startswith(_OURS)


def _format_ours(original):
    def formatwarning(message, category, filename, lineno, line=None):
        if _is_ours(category, filename):
            return f"maskattn: warning: {message}\n"
        return original(message, category, filename, lineno, line)

    return formatwarning


class _Handler(logging.Handler):
    def __init__(self, held: Held):
        super().__init__(logging.NOTSET)
        self.held = held

    def emit(self, record):
        if record.name.split(".")[0] == "maskattn" or record.levelno >= logging.ERROR:
            return  # ours, or an error: left to the other handlers (or logging's last resort)
        self.held.lines.append(f"{record.name} {record.levelname}: {record.getMessage()}")


def _da3_logger():
    """DA3's logger module when the package is installed (importing it is cheap: os and sys only)."""
    try:
        from depth_anything_3.utils import logger as mod
    except Exception:  # not installed, or broken: then nothing of it can print
        return None
    return mod if hasattr(getattr(mod, "Logger", None), "log") else None


def _issuer() -> str | None:
    """The file of the frame that called ``warnings.warn`` (whatever its ``stacklevel`` points at)."""
    frame = sys._getframe(2)
    while frame is not None and frame.f_code.co_filename == warnings.__file__:
        frame = frame.f_back
    return frame.f_code.co_filename if frame is not None else None


@contextmanager
def quiet(verbose: bool = False):
    """Hold third-party output back for the block (see the module's docstring); yields the ``Held`` lines."""
    held = Held()
    if verbose:
        yield held
        return
    saved_show, saved_format = warnings.showwarning, warnings.formatwarning

    def showwarning(message, category, filename, lineno, file=None, line=None):
        if _is_ours(category, _issuer()):
            return saved_show(message, category, filename, lineno, file, line)
        held.lines.append(f"{category.__name__}: {message} ({filename}:{lineno})")

    handler = _Handler(held)
    root = logging.getLogger()
    da3 = _da3_logger()
    da3_log = da3.Logger.log if da3 is not None else None

    def log(self, level_str, *args, **kwargs):
        if level_str.split(":")[0].strip() == "ERROR":
            return da3_log(self, level_str, *args, **kwargs)
        if self.level >= da3.LOG_LEVELS.get(level_str.split(":")[0].strip(), 0):
            held.lines.append(_ANSI.sub("", f"da3 {level_str.strip(':')} " + " ".join(str(a) for a in args)))

    warnings.showwarning, warnings.formatwarning = showwarning, _format_ours(saved_format)
    root.addHandler(handler)
    if da3 is not None:
        da3.Logger.log = log
    _HOLDING.append(held)
    interrupted = False
    try:
        yield held
    except KeyboardInterrupt:
        interrupted = True  # the command's last line is the interrupt's (maskattn.interrupt)
        raise
    finally:
        _HOLDING.remove(held)
        warnings.showwarning, warnings.formatwarning = saved_show, saved_format
        root.removeHandler(handler)
        if da3 is not None:
            da3.Logger.log = da3_log
        line = held.summary()
        if line and not interrupted:
            print(line, file=sys.stderr)


@contextmanager
def bars_hidden(*modules):
    """Inside a ``quiet()`` block (not verbose), the tqdm progress bars that the named third-party modules draw
    (each module's own ``tqdm`` name, e.g. SAM2's "propagate in video") are not drawn; each is counted as one
    held line. Outside ``quiet()``, or with ``--verbose``, nothing changes. The modules must be imported."""
    if not _HOLDING:
        yield
        return
    held = _HOLDING[-1]
    saved = {}
    for name in modules:
        mod = sys.modules.get(name)
        real = getattr(mod, "tqdm", None)
        if real is None:
            continue

        def hidden(*args, _real=real, _name=name, **kwargs):
            held.lines.append(f"{_name.split('.')[0]} progress bar: {kwargs.get('desc') or 'unnamed'}")
            return _real(*args, **{**kwargs, "disable": True})

        saved[name] = real
        mod.tqdm = hidden
    try:
        yield
    finally:
        for name, real in saved.items():
            sys.modules[name].tqdm = real
