"""LearnedReconstructor — a small VGGT-shaped multi-view network, trained on the synthetic world (``maskattn.models.train``).

The shape follows VGGT (``/work/shared/reference/MODEL-FACTS.md``) at a size that trains on two CPU
cores: a DINO-style patch embedding (a convolution whose kernel is its stride), per frame
``[camera, register×4, patches]`` (frame 0 has its own camera and register tokens, as VGGT's reference
frame does), alternating frame attention (B·S rows of one frame's tokens) and global attention (B rows
of all frames' tokens), every attention through ``F.scaled_dot_product_attention`` with no mask
argument. Two heads read the tokens:

- ``camera_head`` pools the frame's patch tokens beside its camera token and regresses the
  cam2world pose relative to frame 0 (translation + 6-D rotation) and the focal length (in image widths);
- ``depth_head`` takes the patch tokens of several blocks (as a DPT head does), mixes neighbouring
  tokens with 3×3 convolutions and upsamples them by convolution to per-pixel depth and confidence.

Both heads mix tokens across the frame, so a static pixel's depth and every pose see dynamic tokens
unless ``mask_dynamic(..., heads=True)`` neutralises them (``maskattn.masking.heads``).

Example::

    >>> import torch
    >>> model = LearnedReconstructor()
    >>> out = model(torch.rand(1, 3, 3, 48, 64))
    >>> tuple(out["depth"].shape), tuple(out["cam2world"].shape), tuple(out["focal"].shape)
    ((1, 3, 48, 64), (1, 3, 4, 4), (1, 3))
    >>> bool((out["cam2world"][0, 0] == torch.eye(4)).all())      # poses are relative to frame 0
    True
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from maskattn.errors import MaskAttnError
from maskattn.models.learned_camera import GATES, GRID, CameraHead, CompareAttention, rotation_from_6d  # noqa: F401

__all__ = ["LearnedConfig", "LearnedReconstructor", "rotation_from_6d"]


@dataclass(frozen=True)
class LearnedConfig:
    """The architecture; stored in the weights file's metadata so a checkpoint rebuilds its own network.

    Example::

        >>> small = LearnedConfig(depth=1, head_layers=(0,))
        >>> LearnedConfig.from_dict(small.as_dict()) == small                 # what a weights file stores
        True
        >>> small.parameters_count() == sum(p.numel() for p in LearnedReconstructor(small).parameters())
        True
        >>> LearnedConfig.from_dict({"num_heads": 0})                          # checked before anything is built
        Traceback (most recent call last):
        ...
        maskattn.errors.MaskAttnError: a LearnedReconstructor config of integers in range; got num_heads = 0 (from 1 to 256). Fix: ...
    """

    dim: int = 96
    depth: int = 3            # frame + global block pairs
    num_heads: int = 4
    patch_size: int = 8       # a power of two: the depth head upsamples by 2 per stage
    n_register: int = 4
    head_dim: int = 48        # channels of the depth head
    head_layers: tuple = (0, 2)  # blocks (0-based pair index) whose tokens the depth head reads
    max_grid: int = 32        # largest token grid side the position embedding covers
    camera_head: str = "pooled"  # "pooled" (learned-v2); "compare", "compare-embed", "compare-gated", "compare-grid": + frame i → frame 0

    def as_dict(self) -> dict:
        """The fields as JSON values (tuples as lists): what a weights file's metadata stores (``from_dict`` reads)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "LearnedConfig":
        """The config of a weights file's metadata, checked before anything is built (``check``): a crafted
        one (``num_heads`` 0, ``dim`` "96", a network of terabytes) is a ``MaskAttnError``, never an allocation."""
        if not isinstance(d, dict):
            raise MaskAttnError("a LearnedReconstructor config: a JSON object of its fields", got=type(d).__name__,
                                fix="retrain with `python -m maskattn.models.train --out FILE`")
        known = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in cls.__dataclass_fields__}
        merged = {**asdict(cls()), **known}
        _check_fields(merged)
        config = cls(**merged)
        config.check()
        return config

    def parameters_count(self) -> int:
        """The network's parameter count, computed from the config alone (the formula of its modules; equal to
        ``sum(p.numel() for p in LearnedReconstructor(config).parameters())``)."""
        D, P, C, L, k = self.dim, self.patch_size, self.head_dim, len(self.head_layers), 1 + self.n_register
        block = 2 * 2 * D + (3 * D * D + 3 * D) + 2 * 2 * (D // self.num_heads) + (D * D + D) \
            + (4 * D * D + 4 * D) + (4 * D * D + D)
        camera = 2 * D + (2 * D * D + D) + (D * D + D) + (D * 10 + 10)
        if self.camera_head != "pooled":  # CompareAttention: q, k, their norms; its 6·heads moments widen the MLP's input
            H = self.num_heads
            shared = self.camera_head != "compare"  # one projection for q and k, and a temperature
            camera += 2 * D + (1 if shared else 2) * (D * D + D) + 2 * 2 * (D // H) + 6 * H * D + shared
            if self.camera_head == "compare-gated":  # GATES pooling weights from the final tokens, 2·heads flows each
                camera += (D * GATES + GATES) + GATES * 2 * H * D
            if self.camera_head == "compare-grid":  # conv over [flow, 1/depth, flow/depth] on the token grid, pooled
                cin = 4 * H + 1
                camera += (cin * GRID * 9 + GRID) + (GRID * GRID * 9 + GRID) + GRID * D
        depth_head = L * 2 * D + L * (D * C + C) + (C * C * 9 + C)
        c = C
        for _ in range(int(math.log2(P))):
            depth_head += c * (c // 2) * 9 + c // 2
            c //= 2
        depth_head += c * 2 * 9 + 2
        return (3 * D * P * P + D) + 2 * self.max_grid * D + 2 * k * D + 2 * self.depth * block + camera + depth_head

    def check(self) -> None:
        """Refuse (``MaskAttnError``) a config outside the ranges this network is built for, or larger than
        ``MAX_PARAMETERS`` — checked from the numbers alone, before anything is allocated."""
        _check_fields(asdict(self))
        P = self.patch_size
        bad = []
        if P & (P - 1):
            bad.append(f"patch_size {P} (a power of two)")
        if self.dim % self.num_heads:
            bad.append(f"dim {self.dim} not divisible by num_heads {self.num_heads}")
        if any(not 0 <= i < self.depth for i in self.head_layers):
            bad.append(f"head_layers {self.head_layers} not within depth {self.depth}")
        if self.head_dim < P:
            bad.append(f"head_dim {self.head_dim} below patch_size {P} (the depth head halves it per stage)")
        if bad:
            raise MaskAttnError("a LearnedReconstructor config it can be built from", got="; ".join(bad),
                                fix="retrain with `python -m maskattn.models.train --out FILE`")
        n = self.parameters_count()
        if n > MAX_PARAMETERS:
            raise MaskAttnError(f"a LearnedReconstructor config of at most {MAX_PARAMETERS:,} parameters",
                                got=f"{n:,} parameters (dim {self.dim}, depth {self.depth})",
                                fix="retrain with `python -m maskattn.models.train --out FILE`")


MAX_PARAMETERS = 50_000_000  # the shipped network has 770 490; a config beyond this is not one this project trains
# field: (smallest, largest) for the ints; head_layers a list of ints
_RANGES = {"dim": (1, 4096), "depth": (1, 64), "num_heads": (1, 256), "patch_size": (2, 64), "n_register": (0, 64),
           "head_dim": (1, 4096), "max_grid": (1, 1024)}


CAMERA_HEADS = ("pooled", "compare", "compare-embed", "compare-gated", "compare-grid")


def _check_fields(d: dict) -> None:
    bad = []
    for k, (lo, hi) in _RANGES.items():
        v = d.get(k)
        if type(v) is not int:  # not bool, not "96", not 96.0
            bad.append(f"{k} = {v!r} (an integer)")
        elif not lo <= v <= hi:
            bad.append(f"{k} = {v} (from {lo} to {hi})")
    hl = d.get("head_layers")
    if not isinstance(hl, (tuple, list)) or not 1 <= len(hl) <= 64 or any(type(i) is not int for i in hl):
        bad.append(f"head_layers = {hl!r} (1 to 64 integers)")
    if d.get("camera_head") not in CAMERA_HEADS:
        bad.append(f"camera_head = {d.get('camera_head')!r} (one of {', '.join(CAMERA_HEADS)})")
    if bad:
        raise MaskAttnError("a LearnedReconstructor config of integers in range", got="; ".join(bad),
                            fix="retrain with `python -m maskattn.models.train --out FILE`")


class Attention(nn.Module):
    """Self-attention with q/k normalisation (as VGGT's), through SDPA, no mask argument."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(dim // num_heads)
        self.k_norm = nn.LayerNorm(dim // num_heads)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = rearrange(self.qkv(x), "b n (three h d) -> three b h n d", three=3, h=self.num_heads)
        out = F.scaled_dot_product_attention(self.q_norm(q), self.k_norm(k), v)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class DepthHead(nn.Module):
    """[(B·S, T, C) tokens of several blocks] → (B·S, 2, H, W): raw depth and raw confidence, by conv upsampling."""

    def __init__(self, dim: int, channels: int, n_inputs: int, patch_start: int, patch_size: int):
        super().__init__()
        self.patch_start = patch_start
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(n_inputs))
        self.projs = nn.ModuleList(nn.Linear(dim, channels) for _ in range(n_inputs))
        self.mix = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.GELU())
        stages, c = [], channels
        for _ in range(int(math.log2(patch_size))):
            stages.append(nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                                        nn.Conv2d(c, c // 2, 3, padding=1), nn.GELU()))
            c //= 2
        self.up = nn.Sequential(*stages)
        self.out = nn.Conv2d(c, 2, 3, padding=1)

    def forward(self, tokens: list, h: int, w: int) -> torch.Tensor:
        feats = sum(proj(norm(t[:, self.patch_start:])) for t, norm, proj in zip(tokens, self.norms, self.projs))
        x = rearrange(feats, "bs (h w) c -> bs c h w", h=h, w=w)
        return self.out(self.up(self.mix(x)))


class LearnedReconstructor(nn.Module):
    """A small VGGT-shaped reconstructor: images (B, S, 3, H, W) in [0, 1] → depth, confidence, poses, focal.

    Outputs: ``depth`` and ``depth_conf`` (B, S, H, W; depth in the units of its translations, conf ≥ 1),
    ``cam2world`` (B, S, 4, 4, OpenCV, frame 0 = identity), ``focal`` (B, S) in pixels of the input width,
    ``patch_tokens`` (B, S, h, w, C) and ``special_tokens`` (B, S, 1 + n_register, C).
    H and W must be multiples of ``patch_size``.

    Example::

        >>> import torch
        >>> model = LearnedReconstructor(LearnedConfig(depth=1, head_layers=(0,)), seed=0)
        >>> with torch.no_grad():
        ...     out = model(torch.rand(1, 2, 3, 16, 24))                        # 2 frames of 16×24, patches of 8
        >>> tuple(out["depth"].shape), tuple(out["patch_tokens"].shape), bool((out["depth_conf"] >= 1).all())
        ((1, 2, 16, 24), (1, 2, 2, 3, 96), True)
        >>> bool((out["cam2world"][0, 0] == torch.eye(4)).all())                # frame 0 is the reference
        True
    """

    maskattn_adapter = "learned"  # the layouts mask_dynamic reads from this model's configuration (masking/adapters/learned.py)

    def __init__(self, config: LearnedConfig | None = None, seed: int = 0):
        super().__init__()
        cfg = self.config = config or LearnedConfig()
        cfg.check()  # types, ranges and the parameter count, before anything is allocated
        P = cfg.patch_size
        self.patch_size, self.patch_start = P, 1 + cfg.n_register
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.patch_embed = nn.Conv2d(3, cfg.dim, kernel_size=P, stride=P)
            self.row_embed = nn.Parameter(torch.randn(cfg.max_grid, cfg.dim) * 0.02)
            self.col_embed = nn.Parameter(torch.randn(cfg.max_grid, cfg.dim) * 0.02)
            # [camera, register×n] for frame 0 and for every other frame.
            self.special_tokens = nn.Parameter(torch.randn(2, self.patch_start, cfg.dim) * 0.02)
            self.frame_blocks = nn.ModuleList(Block(cfg.dim, cfg.num_heads) for _ in range(cfg.depth))
            self.global_blocks = nn.ModuleList(Block(cfg.dim, cfg.num_heads) for _ in range(cfg.depth))
            self.camera_head = CameraHead(cfg.dim, self.patch_start, num_heads=cfg.num_heads,
                                          compare=None if cfg.camera_head == "pooled" else cfg.camera_head)
            self.depth_head = DepthHead(cfg.dim, cfg.head_dim, len(cfg.head_layers), self.patch_start, P)
        self.eval()

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise MaskAttnError("images (B, S, 3, H, W)", got=f"shape {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        P, C, k = self.patch_size, self.config.dim, self.patch_start
        h, w = H // P, W // P
        if H % P or W % P or max(h, w) > self.config.max_grid:
            raise MaskAttnError(f"H and W multiples of {P}, at most {P * self.config.max_grid}",
                                got=f"{H}×{W}", fix=f"resize the frames, e.g. to {8 * P}×{10 * P}")
        x = self.patch_embed(rearrange(images, "b s c hh ww -> (b s) c hh ww") * 4 - 2)
        pos = (self.row_embed[:h, None] + self.col_embed[None, :w]).reshape(h * w, C)
        embed = rearrange(x, "bs c h w -> bs (h w) c")  # appearance only: what camera_head="compare-embed" matches
        x = embed + pos
        special = torch.cat([self.special_tokens[:1], self.special_tokens[1:].expand(S - 1, -1, -1)])
        special = special.unsqueeze(0).expand(B, -1, -1, -1).reshape(B * S, k, C)
        x = torch.cat([special, x], dim=1)  # (B·S, T, C)
        T, taps = x.shape[1], []
        for i, (frame_block, global_block) in enumerate(zip(self.frame_blocks, self.global_blocks)):
            x = frame_block(x)
            x = global_block(x.reshape(B, S * T, C)).reshape(B * S, T, C)
            if i in self.config.head_layers:
                taps.append(x)
        dense = self.depth_head(taps, h, w)
        inv_depth = None
        if self.camera_head.grid is not None:  # the depth head's inverse depth at token resolution, no gradient
            inv = F.avg_pool2d(torch.exp(-dense[:, :1].detach().clamp(-8, 8)), P)
            inv_depth = inv / inv.mean(dim=(2, 3), keepdim=True)
        cam = self.camera_head(x, S, h, w, embed if self.camera_head.on_embed else None, inv_depth).reshape(B, S, 10)
        dense = rearrange(dense, "(b s) two hh ww -> two b s hh ww", b=B)
        pose = torch.eye(4, dtype=cam.dtype, device=cam.device).repeat(B, S, 1, 1)  # on the input's device (CUDA)
        rot = rotation_from_6d(cam[..., 3:9] + torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=cam.dtype, device=cam.device))
        pose[:, 1:, :3, :3], pose[:, 1:, :3, 3] = rot[:, 1:], cam[:, 1:, :3]
        return {
            "depth": torch.exp(dense[0].clamp(-8, 8)),
            "depth_conf": 1 + torch.exp(dense[1].clamp(-8, 8)),
            "cam2world": pose,
            "focal": torch.exp(cam[..., 9]) * W,
            "patch_tokens": rearrange(x[:, k:], "(b s) (h w) c -> b s h w c", b=B, h=h),
            "special_tokens": x[:, :k].reshape(B, S, k, C),
        }
