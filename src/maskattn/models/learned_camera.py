"""The learned model's camera heads (``maskattn.models.learned``): the pooled head the shipped weights use and the
``compare`` variants that match every frame's patches against frame 0's (issue #37's pilots, ``MODEL.md``).

Example::

    >>> import torch
    >>> R = rotation_from_6d(torch.tensor([[1.0, 0, 0, 0, 1, 0]]))
    >>> R.shape
    torch.Size([1, 3, 3])
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

__all__ = ["CameraHead", "CompareAttention", "rotation_from_6d", "GATES", "GRID"]

GATES = 4  # camera_head="compare-gated": flow poolings weighted by the final tokens (which know depth: parallax)
GRID = 32  # camera_head="compare-grid": channels of the conv over the per-token flow and inverse depth


def rotation_from_6d(r: torch.Tensor) -> torch.Tensor:
    """(…, 6) → (…, 3, 3) rotation by Gram–Schmidt of two columns (Zhou et al. 2019).

    >>> R = rotation_from_6d(torch.tensor([[1.0, 0, 0, 0, 1, 0]]))
    >>> bool(torch.allclose(R, torch.eye(3)))
    True
    """
    a, b = r[..., :3], r[..., 3:]
    x = F.normalize(a, dim=-1)
    y = F.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    return torch.stack([x, y, torch.cross(x, y, dim=-1)], dim=-1)


class CompareAttention(nn.Module):
    """Frame i's patch tokens attend to frame 0's: where in frame 0 each patch of frame i is found.

    (B, S·hw, C) queries (every frame's patch tokens) × (B, hw, C) keys (frame 0's) through one
    ``F.scaled_dot_product_attention`` call per head whose values are the keys' grid coordinates, so each
    query's output is the soft position of its match in frame 0; minus its own position, a flow. Per frame
    the flow's moments — its mean and its products with the query's coordinates (an affine flow fit:
    pan / tilt, roll, zoom from forward motion) — are (B·S, 6·heads), what the pose MLP reads beside the
    camera token. The keys are frame 0's patch tokens only: the call's key mask comes from their origins
    (``maskattn/masking/adapters/learned.py`` declares this site without a layout).

    ``shared=True`` (``camera_head="compare-embed"``, which feeds it the patch embedding before the position
    embedding: appearance only) projects queries and keys by one map, so a patch matches its own appearance
    from the first step, sharpens the match by a learned temperature (from 4×) and scales the moments by
    10 (a flow of a few pixels is a few hundredths of the grid).

    >>> att = CompareAttention(16, 2)
    >>> tuple(att(torch.rand(3, 2, 6, 16), 2, 3).shape)        # B=3, S=2 frames of a 2×3 grid → (B·S, 6·heads)
    (6, 12)
    """

    def __init__(self, dim: int, num_heads: int, shared: bool = False):
        super().__init__()
        self.num_heads = num_heads
        self.norm = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.k = None if shared else nn.Linear(dim, dim)  # shared: q's own map (not an alias: safetensors refuses shared tensors)
        self.q_norm = nn.LayerNorm(dim // num_heads)
        self.k_norm = nn.LayerNorm(dim // num_heads)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(4.0))) if shared else None
        self.gain = 10.0 if shared else 1.0

    def forward(self, patches: torch.Tensor, h: int, w: int, weights=None, with_flow: bool = False):
        B, S, N, _ = patches.shape
        x = self.norm(patches)
        q = rearrange(self.q(x), "b s n (g d) -> b g (s n) d", g=self.num_heads)
        k = rearrange((self.q if self.k is None else self.k)(x[:, 0]), "b n (g d) -> b g n d", g=self.num_heads)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, dtype=x.dtype, device=x.device),
                                torch.linspace(-1, 1, w, dtype=x.dtype, device=x.device), indexing="ij")
        grid = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # (hw, 2): x, y in [-1, 1]
        values = grid.expand(B, self.num_heads, N, 2)
        q = self.q_norm(q) if self.log_temperature is None else self.q_norm(q) * self.log_temperature.exp()
        match = F.scaled_dot_product_attention(q, self.k_norm(k), values)  # (B, g, S·hw, 2)
        flow = rearrange(match, "b g (s n) two -> (b s) n (g two)", s=S) - grid.repeat(1, self.num_heads)
        gx, gy = grid[:, :1], grid[:, 1:]
        moments = [flow.mean(1), (flow * gx).mean(1), (flow * gy).mean(1)]
        if weights is not None:  # (B·S, hw, G), summing to 1 over the tokens: G weighted mean flows
            moments.append(torch.einsum("bng,bnc->bgc", weights, flow).flatten(1))
        feats = self.gain * torch.cat(moments, dim=-1)
        return (feats, self.gain * flow) if with_flow else feats  # flow: (B·S, hw, 2·heads)


class CameraHead(nn.Module):
    """(B·S, T, C) tokens → (B·S, 10): translation (3), 6-D rotation (6), log focal in image widths (1).

    Reads the camera token and the mean of the patch tokens (a pooled head, as π³'s and MapAnything's are);
    ``compare="compare"`` adds what ``CompareAttention`` finds of each frame's patch tokens in frame 0's;
    ``compare="compare-embed"`` compares the patch embeddings (``embed``, before the position embedding);
    ``compare="compare-gated"`` adds ``GATES`` means of that flow weighted by sigmoid gates of the final patch
    tokens (normalised by their sum — no softmax, which ``mask_dynamic`` would take for attention): flows
    weighted by what the tokens know of depth, the parallax that tells translation from rotation;
    ``compare="compare-grid"`` is ``compare-embed`` plus a small conv over the per-token flow grid beside the
    depth head's inverse depth at token resolution (``inv_depth``, detached, per frame ÷ its mean) and their
    products, mean-pooled: a translation's flow scales with inverse depth, a rotation's does not."""

    def __init__(self, dim: int, patch_start: int, compare: str | None = None, num_heads: int = 4):
        super().__init__()
        self.patch_start = patch_start
        self.norm = nn.LayerNorm(dim)
        self.on_embed = compare in ("compare-embed", "compare-gated", "compare-grid")
        self.compare = CompareAttention(dim, num_heads, shared=self.on_embed) if compare else None
        self.gates = nn.Linear(dim, GATES) if compare == "compare-gated" else None
        self.grid = nn.Sequential(nn.Conv2d(4 * num_heads + 1, GRID, 3, padding=1), nn.GELU(),
                                  nn.Conv2d(GRID, GRID, 3, padding=1), nn.GELU()) if compare == "compare-grid" else None
        extra = (6 * num_heads if compare else 0) + (GATES * 2 * num_heads if self.gates is not None else 0) \
            + (GRID if self.grid is not None else 0)
        self.mlp = nn.Sequential(nn.Linear(2 * dim + extra, dim), nn.GELU(), nn.Linear(dim, dim), nn.GELU(),
                                 nn.Linear(dim, 10))

    def forward(self, tokens: torch.Tensor, frames: int = 1, h: int = 0, w: int = 0, embed=None,
                inv_depth=None) -> torch.Tensor:
        x = self.norm(tokens)
        pooled = [x[:, 0], x[:, self.patch_start:].mean(dim=1)]
        if self.compare is not None:
            patches = embed if self.on_embed else tokens[:, self.patch_start:]
            weights = None
            if self.gates is not None:
                g = torch.sigmoid(self.gates(x[:, self.patch_start:]))
                weights = g / g.sum(dim=1, keepdim=True)
            patches = patches.reshape(-1, frames, *patches.shape[1:])
            if self.grid is None:
                pooled.append(self.compare(patches, h, w, weights))
            else:  # inv_depth (B·S, 1, h, w)
                feats, flow = self.compare(patches, h, w, weights, with_flow=True)
                flow = rearrange(flow, "bs (h w) c -> bs c h w", h=h, w=w)
                grid = self.grid(torch.cat([flow, inv_depth, flow * inv_depth], dim=1))
                pooled += [feats, grid.mean(dim=(2, 3))]
        return self.mlp(torch.cat(pooled, dim=-1))
