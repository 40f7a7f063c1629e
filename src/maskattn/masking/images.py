"""The images a model really tokenizes: the patch embedding that consumes them, its grid, and the order of the views.

The patch size and the token grid are read from the module that consumes the images — a Conv2d
with kernel == stride whose input has the masks' height and width — on the forward itself, never
from whatever Conv2d the model holds (prediction heads have 1×1 stride-1 convolutions too). Where
the model's own inputs carry the images (a (B, S, 3, H, W) tensor, (S, 3, H, W), or a list / dict
of per-view tensors), each row the patch embedding receives is matched against the input frame the
masks say it is: equal up to a per-channel affine map (the model may normalise). A model that
reorders or subsamples its views is caught there, not mis-masked.
"""

from __future__ import annotations

import torch
from torch import nn

from maskattn.errors import LayoutError


def image_convs(model: nn.Module) -> list[tuple[str, nn.Conv2d]]:
    """Every Conv2d with kernel == stride (a patch embedding candidate; which one consumes the images is observed)."""
    return [(n, m) for n, m in model.named_modules()
            if isinstance(m, nn.Conv2d) and tuple(m.kernel_size) == tuple(m.stride) and m.kernel_size[0] > 1]


def find_images(inputs, H: int, W: int, limit: int = 4) -> list[torch.Tensor]:
    """The tensors in ``inputs`` (tensors, lists, tuples, dicts, nested) whose trailing dims are (3, H, W), in order."""
    found = []

    def walk(x, depth):
        if isinstance(x, torch.Tensor):
            if x.ndim >= 3 and tuple(x.shape[-3:]) == (3, H, W):
                found.append(x)
        elif depth < limit and isinstance(x, (list, tuple)):
            for y in x:
                walk(y, depth + 1)
        elif depth < limit and isinstance(x, dict):
            for y in x.values():
                walk(y, depth + 1)

    walk(inputs, 0)
    return found


def frames_of(found: list[torch.Tensor], B: int, S: int) -> torch.Tensor | None:
    """The input frames as (B, S, 3, H, W) from what ``find_images`` found, or None if they do not add up."""
    if len(found) == 1:
        t = found[0]
        if t.numel() == B * S * t.shape[-3:].numel():
            return t.reshape(B, S, *t.shape[-3:])
        return None
    if len(found) == S and all(t.ndim == 4 and t.shape[0] == B for t in found):
        return torch.stack(found, dim=1)
    return None


def same_frame(x: torch.Tensor, y: torch.Tensor, tol: float = 1e-3) -> bool:
    """Whether image x (3, H, W) is y up to a per-channel affine map (normalisation), to relative precision ``tol``."""
    x = x.detach().float().flatten(1)
    y = y.detach().float().flatten(1).to(x.device)
    yc = y - y.mean(1, keepdim=True)
    xc = x - x.mean(1, keepdim=True)
    var = (yc * yc).sum(1)
    a = torch.where(var > 0, (xc * yc).sum(1) / var.clamp_min(1e-30), torch.zeros_like(var))
    resid = xc - a[:, None] * yc
    return bool((resid.norm(dim=1) <= tol * xc.norm(dim=1) + 1e-6).all())


def check_order(consumed: torch.Tensor, frames: torch.Tensor, order: str, where: str) -> None:
    """Raise ``LayoutError`` unless row r of ``consumed`` (B·S, 3, H, W) is the frame the batch ``order`` says."""
    B, S = frames.shape[:2]
    expected = frames.transpose(0, 1) if order == "sb" else frames
    expected = expected.reshape(B * S, *frames.shape[2:])
    bad = [r for r in range(B * S) if not same_frame(consumed[r], expected[r])]
    if not bad:
        return
    found = {}
    for r in bad[:8]:
        found[r] = next((j for j in range(B * S) if same_frame(consumed[r], expected[j])), None)
    described = ", ".join(f"row {r} holds {'input frame ' + str(j) if j is not None else 'no input frame'}"
                          for r, j in found.items())
    raise LayoutError(
        f"{where}: the patch embedding to receive the input frames in the masks' order ({'view-major' if order == 'sb' else 'frame'} rows)",
        got=f"{described}: the model reorders, subsamples or alters its views before tokenizing",
        fix="use this family's adapter (it follows the model's view order), or give masks in the order the model "
            "tokenizes its views")
