"""The prepared key mask of one attention call shape, and the policy for rows that would have no key left.

A ``KeyMask`` is built once per (layout, rows, keys, device) and reused by every layer with that
shape: (rows, N) bool, True = masked key, with broadcast views for SDPA (``keep``), softmax logits
(``masked``) and additive masks (``bias``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import torch

from maskattn.errors import MaskAttnError
from maskattn.masking import backends

FULL_FRAME_POLICIES = ("unmask", "raise")


@dataclass
class KeyMask:
    label: str
    keymask: torch.Tensor | None  # (rows, N) bool, True = masked; None if nothing is masked
    n_masked: int
    fraction: float
    full_rows: int
    views: dict = field(default_factory=dict)  # (ndim, kind, dtype) -> broadcast view (rows, 1…, 1, N)
    host: torch.Tensor | None = None  # the same mask on the CPU, where it was built: what the compact plan reads

    def view(self, ndim: int, kind: str = "keep", dtype=None) -> torch.Tensor:
        """The key mask shaped (rows, 1…, 1, N) for an ndim-dim call: ``keep`` (bool, True = attend),
        ``masked`` (bool, True = masked) or ``bias`` (0 / −inf in ``dtype``); made once, then reused."""
        k = (ndim, kind, dtype)
        v = self.views.get(k)
        if v is None:
            rows, n = self.keymask.shape
            m = self.keymask.view((rows,) + (1,) * (ndim - 2) + (n,))
            if kind == "keep":
                v = ~m
            elif kind == "masked":
                v = m
            else:
                v = torch.zeros(m.shape, dtype=dtype, device=m.device).masked_fill_(m, float("-inf"))
            self.views[k] = v
        return v

    def chosen(self, backend: str, n_keys: int, model_mask: bool, device_type: str) -> str:
        """``backends.choose`` for a call with this key mask (it depends on nothing else): asked once per
        (backend, keys, model mask, device type), then reused."""
        k = ("backend", backend, n_keys, model_mask, device_type)
        c = self.views.get(k)
        if c is None:
            c = self.views[k] = backends.choose(backend, n_keys, self.fraction, model_mask, device_type)
        return c

    def compact(self) -> tuple:
        """The kept-key indices of this key mask for ``compact`` (``backends.compact_plan``): made once, then reused."""
        plan = self.views.get("compact")
        if plan is None:
            source = self.host if self.host is not None else self.keymask
            plan = self.views["compact"] = backends.compact_plan(source, self.keymask.device)
        return plan

    def block_mask(self, q_len: int):
        """The flex_attention ``BlockMask`` of this key mask for ``q_len`` queries: built once, then reused by
        every call of this layout in the block (``backends.flex_block_mask``)."""
        k = ("flex", q_len)
        bm = self.views.get(k)
        if bm is None:
            bm = self.views[k] = backends.flex_block_mask(~self.keymask, q_len)
        return bm


def build(label: str, keymask: torch.Tensor, device, *, where: str, policy: str, seen_warnings: list) -> KeyMask:
    """A ``KeyMask`` from a (rows, N) bool mask, applying the full-row policy (``"unmask"`` warns, ``"raise"`` raises)."""
    n = keymask.shape[1]
    counts = keymask.sum(dim=1)  # masked keys per row: one reduction gives the full rows and the total
    dead = counts == n
    full_rows, n_masked = torch.stack((dead.sum(), counts.sum())).tolist()  # one read-back for both
    if full_rows:
        msg = (f"{where}: {full_rows} attention row(s) would have every key masked (a frame whose "
               "patches are all dynamic, in a layer without special tokens)")
        if policy == "raise":
            raise MaskAttnError(msg.replace("would have", "to have at least one static key, but"),
                                fix='pass full_frame="unmask" to leave such rows unmasked in that layer')
        if msg not in seen_warnings:
            seen_warnings.append(msg)
            warnings.warn(msg + "; their keys are left unmasked there (full_frame='unmask')", stacklevel=6)
        keymask = keymask.clone()
        keymask[dead] = False
        n_masked = int(counts.masked_fill(dead, 0).sum())
    any_masked = n_masked > 0
    fraction = n_masked / keymask.numel() if keymask.numel() else float("nan")  # exact (was a float32 mean)
    return KeyMask(label, keymask.to(device) if any_masked else None, n_masked, fraction, full_rows,
                   host=keymask if any_masked and keymask.device.type == "cpu" else None)
