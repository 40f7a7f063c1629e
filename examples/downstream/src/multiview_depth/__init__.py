"""A tiny multi-view depth network of its own, masked with ``maskattn.mask_dynamic``: no maskattn code in it.

The network is ordinary PyTorch: a patch embedding, a class token per view, ``nn.TransformerEncoder`` layers over
the tokens of every view at once, and a per-patch depth head. ``masked_depth`` runs it with the keys of the
patches that hold a moving object masked out of every attention call.

Example::

    >>> import torch
    >>> from multiview_depth import MultiViewDepth, masked_depth
    >>> model = MultiViewDepth()
    >>> images = torch.rand(1, 3, 3, 32, 32)                      # (B, S, 3, H, W)
    >>> moving = torch.zeros(1, 3, 32, 32, dtype=torch.bool); moving[:, :, :8, :8] = True
    >>> masked_depth(model, images, moving).shape
    torch.Size([1, 3, 32, 32])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from maskattn import mask_dynamic

__all__ = ["MultiViewDepth", "masked_depth"]


class MultiViewDepth(nn.Module):
    """Depth (B, S, H, W) > 0 for images (B, S, 3, H, W); H and W multiples of ``patch``. Random, seeded weights."""

    def __init__(self, patch: int = 8, dim: int = 32, heads: int = 4, layers: int = 2, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.patch = patch
        self.embed = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)
        self.cls = nn.Parameter(torch.randn(1, 1, dim) * 0.5)
        layer = nn.TransformerEncoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True)
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(dim, patch * patch)
        self.eval()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        B, S, _, H, W = images.shape
        P = self.patch
        x = self.embed(images.flatten(0, 1))                            # (B·S, C, h, w)
        h, w = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)                                 # (B·S, h·w, C)
        x = torch.cat([self.cls.expand(B * S, -1, -1), x], dim=1)        # a class token before each view's patches
        x = self.blocks(x.reshape(B, S * (1 + h * w), -1))               # every view attends to every view
        patches = x.reshape(B * S, 1 + h * w, -1)[:, 1:]
        d = self.head(patches).reshape(B, S, h, w, P, P).permute(0, 1, 2, 4, 3, 5).reshape(B, S, H, W)
        return F.softplus(d) + 0.1


def masked_depth(model: MultiViewDepth, images: torch.Tensor, moving: torch.Tensor) -> torch.Tensor:
    """``model(images)`` with every patch that touches a ``moving`` pixel (B, S, H, W) hidden from attention."""
    with torch.no_grad(), mask_dynamic(model, moving):
        depth: torch.Tensor = model(images)
    return depth
