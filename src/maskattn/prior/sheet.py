"""A contact sheet: a grid of frames with the dynamic prior outlined, to look at before a long run.

The mask is drawn as a magenta outline over a light magenta tint — magenta (255, 0, 255) is rare in
real scenes (a red cup under a red overlay disappears; under magenta it stays visible) — and each tile
carries its frame number and the share of its pixels the prior marks.

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "sheet.png"
    >>> contact_sheet(p, np.zeros((5, 8, 8), bool), frames=np.zeros((5, 8, 8, 3), np.uint8), columns=3)
    [0, 1, 2, 3, 4]
"""

from __future__ import annotations

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError

__all__ = ["contact_sheet", "outline", "MASK_COLOUR"]

MASK_COLOUR = (255, 0, 255)
_LABEL = 14  # pixels of the label strip above each tile


def outline(mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` (H, W) bool with a 4-neighbour outside it (the image border does not count: a mask
    cut by the border is left open there).

    >>> import numpy as np
    >>> m = np.zeros((5, 5), bool); m[1:4, 1:4] = True
    >>> int(outline(m).sum()), bool(outline(m)[2, 2])
    (8, False)
    """
    m = np.pad(np.asarray(mask, bool), 1, mode="edge")
    inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return m[1:-1, 1:-1] & ~inner


def contact_sheet(path, prior: np.ndarray, frames: np.ndarray | None = None, *, count: int = 12, columns: int = 4,
                  alpha: float = 0.3, min_width: int = 192) -> list[int]:
    """Write a PNG grid of ``count`` evenly spaced frames (grey if no ``frames``) with ``prior`` (T, H, W)
    outlined in magenta, each tile labelled with its frame number; tiles narrower than ``min_width`` are
    enlarged (nearest neighbour). Returns the frame numbers shown."""
    from PIL import Image, ImageDraw

    prior = np.asarray(prior, bool)
    if prior.ndim != 3 or len(prior) == 0:
        raise MaskAttnError("a prior of shape (T, H, W) with T ≥ 1", got=f"shape {prior.shape}")
    T, H, W = prior.shape
    if frames is not None and np.shape(frames)[:3] != (T, H, W):
        raise MaskAttnError(f"frames of shape ({T}, {H}, {W}, 3) to go with the prior", got=f"shape {np.shape(frames)}",
                            fix="pass the frames the prior was built for, or none")
    k = max(1, -(-min_width // W))
    h, w = H * k, W * k
    picks = np.unique(np.linspace(0, T - 1, min(count, T)).round().astype(int))
    columns = min(columns, len(picks))
    rows = -(-len(picks) // columns)
    cell_h, cell_w = h + _LABEL + 2, w + 2
    sheet = np.full((rows * cell_h, columns * cell_w, 3), 255, np.uint8)
    colour = np.array(MASK_COLOUR, float)
    labels = []
    for n, t in enumerate(picks):
        base = (np.asarray(frames[t]) if frames is not None else np.full((H, W, 3), 128, np.uint8)).astype(float)
        m = prior[t]
        base[m] = (1 - alpha) * base[m] + alpha * colour
        tile = base.repeat(k, 0).repeat(k, 1)
        edge = outline(m.repeat(k, 0).repeat(k, 1))
        if k > 1:  # a 2-pixel line once the tile is enlarged
            edge |= outline(~m.repeat(k, 0).repeat(k, 1)) & ~edge
        tile[edge] = colour
        r, c = divmod(n, columns)
        y, x = r * cell_h + _LABEL, c * cell_w
        sheet[y:y + h, x:x + w] = tile.astype(np.uint8)
        labels.append((x + 2, r * cell_h + 1, f"frame {t}  ({100 * m.mean():.0f}% masked)"))
    img = Image.fromarray(sheet)
    draw = ImageDraw.Draw(img)
    for x, y, text in labels:
        draw.text((x, y), text, fill=(0, 0, 0))
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG")
    return [int(t) for t in picks]
