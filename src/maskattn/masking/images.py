"""The images a model really tokenizes: the patch embedding that consumes them, its grid, and the order of the views.

The patch size and the token grid are read from the module that consumes the images — a Conv2d
with kernel == stride whose input has the masks' height and width — on the forward itself, never
from whatever Conv2d the model holds (prediction heads have 1×1 stride-1 convolutions too). Where
the model's own inputs carry the images (a (B, S, 3, H, W) tensor, (S, 3, H, W), or a list / dict
of per-view tensors), each row the patch embedding receives is matched against the input frame the
masks say it is: equal up to a per-channel affine map (the model may normalise). A model that
reorders or subsamples its views is caught there, not mis-masked. The proof costs what a checksum
does (``check_order``): the input tensor itself, or a fingerprint of each frame on a fixed strided
grid; every pixel is compared only where fingerprints cannot tell the frames apart.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from maskattn.errors import LayoutError


def image_convs(model: nn.Module, named=None) -> list[tuple[str, nn.Conv2d]]:
    """Every Conv2d with kernel == stride (a patch embedding candidate; which one consumes the images is observed).
    ``named``: ``list(model.named_modules())`` where the caller walked the model already."""
    return [(n, m) for n, m in (named if named is not None else model.named_modules())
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


def tensors_in(x, limit: int = 6):
    """Every tensor in ``x`` (tensors, lists, tuples, dicts, dataclass-like objects' __dict__), nested."""
    if isinstance(x, torch.Tensor):
        yield x
    elif limit and isinstance(x, (list, tuple)):
        for y in x:
            yield from tensors_in(y, limit - 1)
    elif limit and isinstance(x, dict):
        for y in x.values():
            yield from tensors_in(y, limit - 1)
    elif limit and hasattr(x, "__dict__") and not isinstance(x, type):
        for y in vars(x).values():
            yield from tensors_in(y, limit - 1)


class InputFrames:
    """The frames a forward was given, as (B, S) views into the caller's tensors — nothing is copied or stacked.

    ``tensor`` is the (B, S, 3, H, W) view when one tensor holds every frame (for the identity shortcut of
    ``check_order``), else None; ``view(b, s)`` is one (3, H, W) frame either way.
    """

    def __init__(self, views: list[torch.Tensor] | None, B: int, S: int, tensor: torch.Tensor | None = None):
        self._views, self.B, self.S, self.tensor = views, B, S, tensor
        self.version = tensor._version if tensor is not None else None  # written in place since: no shortcut

    @property
    def views(self) -> list[torch.Tensor]:
        """The S (B, 3, H, W) views: made when first asked for (a forward proven on the memory never asks)."""
        if self._views is None:
            with torch._C.DisableTorchFunction():  # maskattn's own indexing: no op of the model's
                self._views = [self.tensor[:, s] for s in range(self.S)]
        return self._views

    def view(self, b: int, s: int) -> torch.Tensor:
        return self.views[s][b]


def frames_of(found: list[torch.Tensor], B: int, S: int) -> InputFrames | None:
    """The input frames from what ``find_images`` found (one tensor of B·S frames, or S per-view tensors of B),
    or None if they do not add up."""
    if len(found) == 1:
        t = found[0]
        if t.numel() == B * S * t.shape[-3:].numel():
            t5 = t.reshape(B, S, *t.shape[-3:])  # a view for every layout in which the frames are whole
            return InputFrames(None, B, S, t5)
        return None
    if len(found) == S and all(t.ndim == 4 and t.shape[0] == B for t in found):
        return InputFrames(list(found), B, S)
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


# ---- the order check at the cost of a checksum ------------------------------------------------------------
# A frame's fingerprint: its pixels on a fixed strided grid of at most SAMPLE_SIDE × SAMPLE_SIDE positions
# (per channel, centred and normalised: a per-channel affine map — the model's normalisation — leaves it alone).
SAMPLE_SIDE = 16
TOL = 1e-3


def _grid(H: int, W: int) -> tuple[slice, slice]:
    sy, sx = max(1, H // SAMPLE_SIDE), max(1, W // SAMPLE_SIDE)
    return slice(sy // 2, None, sy), slice(sx // 2, None, sx)


def _fingerprints(rows: list[torch.Tensor] | torch.Tensor, ys: slice, xs: slice) -> np.ndarray:
    """(N, 3, k) float64 samples of N frames on the grid, centred per channel. The arithmetic is numpy's on
    a few thousand numbers: single-threaded, so it costs the same on a loaded machine as on an idle one."""
    if isinstance(rows, torch.Tensor):
        sample = rows.detach()[:, :, ys, xs].flatten(2)
    else:
        sample = torch.stack([r.detach()[:, ys, xs].flatten(1) for r in rows])
    # widened on the device before the copy: numpy has no bfloat16 (a bf16 patch embedding reads bf16 rows)
    a = sample.to(dtype=torch.float64).cpu().numpy()
    return a - a.mean(-1, keepdims=True)


def tolerance(*tensors: torch.Tensor) -> float:
    """The relative residual two renderings of one frame may differ by: ``TOL``, or a few rounding steps of the
    narrowest floating dtype among ``tensors`` (a bf16 patch embedding receives the fp32 input rounded to
    8 significant bits, then scaled and shifted in bf16; distinct frames differ by far more)."""
    eps = max((torch.finfo(t.dtype).eps for t in tensors if t.dtype.is_floating_point), default=0.0)
    return max(TOL, 4 * eps)


def _affine_match(xc: np.ndarray, yc: np.ndarray, tol: float) -> np.ndarray:
    """``same_frame``'s test, row by row, on centred samples (N, 3, k): bool (N,)."""
    var = (yc * yc).sum(-1)
    a = np.where(var > 0, (xc * yc).sum(-1) / np.maximum(var, 1e-300), 0.0)
    resid = np.linalg.norm(xc - a[..., None] * yc, axis=-1)
    return (resid <= tol * np.linalg.norm(xc, axis=-1) + 1e-6).all(-1)


def _ambiguous(yc: np.ndarray, tol: float) -> bool:
    """Whether two of the expected frames could pass for each other on their fingerprints (conservatively: any
    pair within 2.5× the tolerance in every channel, or a channel constant on the grid). Then a match on the
    fingerprints proves nothing about the order and the full check decides."""
    norm = np.linalg.norm(yc, axis=-1)  # (N, 3)
    if bool((norm <= 1e-12).any()):
        return True
    z = yc / norm[..., None]
    corr = np.abs(np.einsum("ick,jck->cij", z, z))  # (3, N, N)
    close = (corr >= (1 - (2.5 * tol) ** 2) ** 0.5).all(0)
    np.fill_diagonal(close, False)
    return bool(close.any())


def _rows(B: int, S: int, order: str) -> list[tuple[int, int]]:
    """(b, s) of each row the patch embedding receives: view-major (``"sb"``) or frame rows (``"bs"``)."""
    return [(b, s) for s in range(S) for b in range(B)] if order == "sb" else [(b, s) for b in range(B) for s in range(S)]


def _same_memory(consumed: torch.Tensor, frames: InputFrames, order: str) -> bool:
    """Whether ``consumed`` *is* the input tensor, row r at the frame the order says (no pixel to compare)."""
    t5 = frames.tensor
    if t5 is None or t5._version != frames.version or consumed.ndim != 4 or consumed.dtype != t5.dtype or consumed.device != t5.device:
        return False
    B, S = frames.B, frames.S
    cs, ts = consumed.stride(), t5.stride()
    if consumed.shape[0] != B * S or consumed.shape[1:] != t5.shape[2:] or cs[1:] != ts[2:]:
        return False
    # row r starts at the address of its frame, with the frame's shape and strides: it reads the frame's own bytes
    # (addresses, not storage offsets: one pointer each, no storage object made)
    item, base, start = t5.element_size(), consumed.data_ptr(), t5.data_ptr()
    return all(start + (b * ts[0] + s * ts[1]) * item == base + r * cs[0] * item
               for r, (b, s) in enumerate(_rows(B, S, order)))


def check_order(consumed: torch.Tensor, frames: InputFrames, order: str, where: str) -> None:
    """Raise ``LayoutError`` unless row r of ``consumed`` (B·S, 3, H, W) is the frame the batch ``order`` says.

    Cheapest proof first: ``consumed`` is the input tensor itself (same memory, rows where the order puts them);
    else each row's fingerprint matches its frame's and no two frames share a fingerprint (every pixel of a row
    is then compared only for rows that do not match, to confirm before refusing); else — duplicate or blank
    frames, which fingerprints cannot tell apart — every row is compared in full.
    """
    if _same_memory(consumed, frames, order):  # no pixel read, no view made
        return
    B, S = frames.B, frames.S
    pairs = _rows(B, S, order)
    expected = [frames.view(b, s) for b, s in pairs]
    with torch.no_grad():
        ys, xs = _grid(*consumed.shape[-2:])
        tol = tolerance(consumed, *expected[:1])
        xc, yc = _fingerprints(consumed, ys, xs), _fingerprints(expected, ys, xs)
        if _ambiguous(yc, tol):
            bad = [r for r in range(B * S) if not same_frame(consumed[r], expected[r], tol)]
        else:
            ok = _affine_match(xc, yc, tol)
            bad = [r for r in range(B * S) if not bool(ok[r]) and not same_frame(consumed[r], expected[r], tol)]
    if not bad:
        return
    found = {}
    for r in bad[:8]:
        found[r] = next((j for j in range(B * S) if same_frame(consumed[r], expected[j], tol)), None)
    described = ", ".join(f"row {r} holds {'input frame ' + str(j) if j is not None else 'no input frame'}"
                          for r, j in found.items())
    raise LayoutError(
        f"{where}: the patch embedding to receive the input frames in the masks' order ({'view-major' if order == 'sb' else 'frame'} rows)",
        got=f"{described}: the model reorders, subsamples or alters its views before tokenizing",
        fix="use this family's adapter (it follows the model's view order), or give masks in the order the model "
            "tokenizes its views")


def match_rows(consumed: torch.Tensor, frames: InputFrames, order: str, where: str, tokens: torch.Tensor) -> list:
    """(b, s) of the input frame each row of ``consumed`` (rows, 3, H, W) holds, proven on the pixels.

    The plan's batch ``order`` first, then the other one (views concatenated view-major, as DUSt3R and Fast3R do
    for B ≥ 2), then row by row (a patch embedding run on some views only, in any order). A row that matches
    several input frames is accepted only where their masks (``tokens``, (B, S, h·w)) agree, so the choice
    cannot change the mask; a row that matches none is refused."""
    B, S = frames.B, frames.S
    if consumed.shape[0] == B * S:
        for o in (order, "sb" if order == "bs" else "bs"):
            try:
                check_order(consumed, frames, o, where)
                return _rows(B, S, o)
            except LayoutError:
                continue
    everyone = [(b, s) for b in range(B) for s in range(S)]
    expected = [frames.view(b, s) for b, s in everyone]
    with torch.no_grad():
        ys, xs = _grid(*consumed.shape[-2:])
        yc = _fingerprints(expected, ys, xs)
        pairs = []
        for r in range(consumed.shape[0]):
            xc = _fingerprints(consumed[r:r + 1], ys, xs)
            close = _affine_match(np.broadcast_to(xc, yc.shape), yc, TOL)
            hits = [j for j in np.flatnonzero(close) if same_frame(consumed[r], expected[j])]
            if not hits:
                raise LayoutError(
                    f"{where}: every row the patch embedding receives to be one of the model's input frames",
                    got=f"row {r} of {consumed.shape[0]} holds no input frame (the model alters its views before "
                        "tokenizing them)", fix="give masks in the order the model tokenizes its views, with "
                                               "layout= for a model that changes its images")
            if len(hits) > 1 and any(not torch.equal(tokens[everyone[j]], tokens[everyone[hits[0]]]) for j in hits):
                raise LayoutError(
                    f"{where}: each row the patch embedding receives to be told apart from the other input frames",
                    got=f"row {r} holds a frame identical to input frames {[everyone[j] for j in hits]}, whose masks differ",
                    fix="make the frames differ, or give identical frames the same mask")
            pairs.append(everyone[hits[0]])
    return pairs
