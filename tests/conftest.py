"""Shared helpers: deterministic hypothesis settings, mask drawing, perturbation of masked pixels."""

from __future__ import annotations

import os

import numpy as np
import torch
from hypothesis import HealthCheck, settings

# Derandomised so CI is reproducible; the example budget is sized for a 2-core machine.
settings.register_profile("ci", max_examples=50, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("dev", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def random_masks(rng: np.random.Generator, B: int, S: int, H: int, W: int, density: float) -> torch.Tensor:
    """(B, S, H, W) bool: a few random rectangles per frame, roughly ``density`` of the area."""
    m = np.zeros((B, S, H, W), bool)
    for b in range(B):
        for s in range(S):
            for _ in range(rng.integers(0, 4)):
                if rng.random() > density * 2:
                    continue
                h, w = rng.integers(1, H + 1), rng.integers(1, W + 1)
                y, x = rng.integers(0, H - h + 1), rng.integers(0, W - w + 1)
                m[b, s, y:y + h, x:x + w] = True
    return torch.from_numpy(m)


def perturb(images: torch.Tensor, masks: torch.Tensor, seed: int) -> torch.Tensor:
    """Replace every masked pixel of images (B, S, 3, H, W) with other finite values."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(images.shape, generator=g) * 10 - 5  # far outside [0, 1] on purpose
    return torch.where(masks.unsqueeze(2), noise, images)


def token_grid(masks: torch.Tensor, P: int) -> torch.Tensor:
    """Test oracle, written independently of maskattn.tokens: any pixel of a patch → dynamic."""
    B, S, H, W = masks.shape
    out = torch.zeros(B, S, H // P, W // P, dtype=torch.bool)
    for i in range(H // P):
        for j in range(W // P):
            out[:, :, i, j] = masks[:, :, i * P:(i + 1) * P, j * P:(j + 1) * P].flatten(2).any(-1)
    return out


def no_hooks_left(model: torch.nn.Module) -> bool:
    return all(not (m._forward_hooks or m._forward_pre_hooks) for m in model.modules())


def mode_stack_empty() -> bool:
    return torch._C._len_torch_function_stack() == 0
