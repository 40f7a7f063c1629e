"""The one error type maskattn raises on bad input, and its documented subclasses.

Every message says three things: what was expected, what came, and how to fix it.
Catch ``MaskAttnError`` to handle any of them.

Example::

    >>> from maskattn import MaskAttnError
    >>> try:
    ...     raise MaskAttnError("expected 3 frames", got="5 frames", fix="pass one mask per frame")
    ... except MaskAttnError as err:
    ...     print(err)
    expected 3 frames; got 5 frames. Fix: pass one mask per frame
"""

from __future__ import annotations


class MaskAttnError(ValueError):
    """Bad input or an attention call that cannot be masked exactly.

    Subclasses ``ValueError`` so code that already guards against bad values keeps working.
    """

    def __init__(self, expected: str, *, got: str | None = None, fix: str | None = None):
        self.expected, self.got, self.fix = expected, got, fix
        text = expected
        if got is not None:
            text += f"; got {got}"
        if fix is not None:
            text += f". Fix: {fix}"
        super().__init__(text)


class LayoutError(MaskAttnError):
    """An attention call whose token layout cannot be mapped onto the masks (shapes, frames, grid)."""


class UnmaskableAttentionError(MaskAttnError):
    """An attention module ran, but maskattn saw no attention computation in it that it could mask."""


class WriteError(MaskAttnError, OSError):
    """A write the operating system refused (disk full, read-only, quota): names the path and the free space of its
    filesystem (``maskattn.atomic.write_failed``). Also an ``OSError`` (with its ``errno``), so code that catches
    those keeps working."""

    def __str__(self) -> str:  # the message, not OSError's "[Errno …] strerror: filename"
        return BaseException.__str__(self)


class MissingExtraError(MaskAttnError, ImportError):
    """A module of the pipeline or the command line imported where the extra it needs is not installed (a core
    install: torch and numpy only). Names the extra, the missing modules and the ``pip install`` that adds them
    (``maskattn.extras.require``). Also an ``ImportError``, so ``pytest.importorskip`` and ``except ImportError``
    keep working."""
