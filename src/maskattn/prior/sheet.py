"""A contact sheet: a grid of frames with the dynamic prior overlaid in red, to look at before a long run.

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "sheet.png"
    >>> contact_sheet(p, np.zeros((5, 8, 8), bool), frames=np.zeros((5, 8, 8, 3), np.uint8), columns=3)
    >>> p.exists()
    True
"""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path

__all__ = ["contact_sheet"]


def contact_sheet(path, prior: np.ndarray, frames: np.ndarray | None = None, *, count: int = 12, columns: int = 4,
                  alpha: float = 0.5) -> None:
    """Write a PNG grid of ``count`` evenly spaced frames (grey if no ``frames``) with ``prior`` (T, H, W) in red."""
    from PIL import Image

    T, H, W = prior.shape
    picks = np.unique(np.linspace(0, T - 1, min(count, T)).round().astype(int))
    rows = -(-len(picks) // columns)
    sheet = np.full((rows * (H + 2), columns * (W + 2), 3), 255, np.uint8)
    for n, t in enumerate(picks):
        base = (frames[t] if frames is not None else np.full((H, W, 3), 128, np.uint8)).astype(float)
        red = np.array([255.0, 0, 0])
        base[prior[t]] = (1 - alpha) * base[prior[t]] + alpha * red
        r, c = divmod(n, columns)
        sheet[r * (H + 2):r * (H + 2) + H, c * (W + 2):c * (W + 2) + W] = base.astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(sheet).save(tmp, format="PNG")
