"""Quickstart: mask a moving "hand" out of every attention call of the stand-in model, and prove it.

Runs on CPU in a second. The model is maskattn's tiny random-weight stand-in (no download); swap in
your own reconstructor — the ``with mask_dynamic(model, masks):`` line stays the same.

    python examples/quickstart.py
"""

from __future__ import annotations

import numpy as np
import torch

from maskattn import mask_dynamic
from maskattn.testing import TinyReconstructor


def moving_hand_clip(frames: int = 6, size: int = 112, seed: int = 0):
    """A textured clip with a bright disc (the "hand") sliding across it, and its masks."""
    rng = np.random.default_rng(seed)
    background = rng.random((3, size, size), dtype=np.float32)
    yy, xx = np.mgrid[:size, :size]
    images, masks = [], []
    for t in range(frames):
        cy, cx = size * 0.6, size * (0.2 + 0.6 * t / max(frames - 1, 1))
        disc = (yy - cy) ** 2 + (xx - cx) ** 2 < (size * 0.15) ** 2
        img = background.copy()
        img[:, disc] = np.array([0.9, 0.7, 0.6], np.float32)[:, None]
        images.append(img)
        masks.append(disc)
    return torch.from_numpy(np.stack(images))[None], torch.from_numpy(np.stack(masks))[None]


def static_change(a: dict, b: dict, static_tokens: torch.Tensor) -> float:
    """Largest absolute change of the static outputs between two runs."""
    parts = [(a["patch_tokens"][static_tokens] - b["patch_tokens"][static_tokens]).abs().max(),
             (a["special_tokens"] - b["special_tokens"]).abs().max(), (a["pose"] - b["pose"]).abs().max()]
    return float(max(parts))


@torch.no_grad()  # not torch.set_grad_enabled(False): the demo runs this file in its own process, and would keep it
def main() -> None:
    model = TinyReconstructor(global_tokens=1, seed=0)
    images, masks = moving_hand_clip()
    P = model.patch_size
    # The same images with every "hand" pixel replaced by something else entirely.
    other = torch.rand(images.shape, generator=torch.Generator().manual_seed(1))  # seeded: the same numbers every run
    changed = torch.where(masks.unsqueeze(2), other * 4 - 2, images)
    static = ~torch.nn.functional.max_pool2d(masks.float(), P).bool()

    with mask_dynamic(model, masks, audit=True) as session:
        masked_a, masked_b = model(images), model(changed)
    plain_a, plain_b = model(images), model(changed)

    print(f"stand-in model: {type(model).__name__} (random weights), clip {tuple(images.shape)}, "
          f"{100 * masks.float().mean():.1f}% of pixels dynamic, {100 * (~static).float().mean():.1f}% of tokens")
    print("\nattention calls masked, per module:")
    print(session.summary())
    print(f"\nlargest attention weight on a masked key:        {session.max_masked_weight()!r}")
    print(f"largest change of static outputs, with masking:   {static_change(masked_a, masked_b, static):.3g}")
    print(f"largest change of static outputs, without it:     {static_change(plain_a, plain_b, static):.3g}")
    print("\n→ with the mask, what happens under the hand cannot reach the static scene's tokens, pose or depth.")


if __name__ == "__main__":
    main()
