"""Shared helpers: deterministic hypothesis settings, mask drawing, perturbation of masked pixels, and the
kernel conditions a run is under.

``make test`` runs the suite twice: as it is, then the exactness tests (``-m exactness``) again with
``MASKATTN_TEST_THREADS=1`` and ``MASKATTN_TEST_LAYOUT=channels_last`` — torch on one thread, and every image a
test hands a model through ``as_test_layout`` laid out channels-last per frame. A bit-identity test that holds
only because two different kernels happen to agree on this CPU (another layout, another thread count on one
side) fails there on any machine.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import numpy as np
import torch
import pytest
from hypothesis import HealthCheck, settings

# Derandomised so CI is reproducible; the example budget is sized for a 2-core machine.
settings.register_profile("ci", max_examples=50, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("dev", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

LAYOUT = os.environ.get("MASKATTN_TEST_LAYOUT", "contiguous")
if LAYOUT not in ("contiguous", "channels_last"):
    raise ValueError(f"MASKATTN_TEST_LAYOUT in ('contiguous', 'channels_last'); got {LAYOUT!r}")
if os.environ.get("MASKATTN_TEST_THREADS"):
    torch.set_num_threads(int(os.environ["MASKATTN_TEST_THREADS"]))


@pytest.fixture(autouse=True)
def _grad_mode_is_left_as_found():
    """A test, or the code it ran, that leaves torch's grad mode switched would break every later test that trains
    (and a user's training after a maskattn call): it fails here, named, and the mode is put back."""
    before = torch.is_grad_enabled()
    yield
    after = torch.is_grad_enabled()
    torch.set_grad_enabled(before)
    assert after == before, f"torch's grad mode was {before} before this test and {after} after it"


def as_test_layout(x):
    """Images (any tensor whose third-last dim is 3, inside lists / tuples / dicts too) in this run's layout:
    unchanged, or channels-last per frame (the strides a permuted H×W×3 decode gives)."""
    if LAYOUT == "contiguous":
        return x
    if isinstance(x, torch.Tensor):
        return x.movedim(-3, -1).contiguous().movedim(-1, -3) if x.ndim >= 4 and x.shape[-3] == 3 else x
    if isinstance(x, (list, tuple)):
        return type(x)(as_test_layout(y) for y in x)
    if isinstance(x, dict):
        return {k: as_test_layout(v) for k, v in x.items()}
    return x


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
    """Replace every masked pixel of images (B, S, 3, H, W) with other finite values, in the images' own layout
    (a contiguous copy of a channels-last input would be compared through another kernel)."""
    from maskattn.verification import laid_out_like

    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(images.shape, generator=g) * 10 - 5  # far outside [0, 1] on purpose
    return laid_out_like(images, torch.where(masks.unsqueeze(2), noise, images))


@contextmanager
def torch_threads(n: int):
    """torch's intra-op threads at ``n`` inside the block (to compare with a Ray task, which runs with its CPUs)."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def token_grid(masks: torch.Tensor, P: int) -> torch.Tensor:
    """Test oracle, written independently of maskattn.tokens: any pixel of a patch → dynamic."""
    B, S, H, W = masks.shape
    out = torch.zeros(B, S, H // P, W // P, dtype=torch.bool)
    for i in range(H // P):
        for j in range(W // P):
            out[:, :, i, j] = masks[:, :, i * P:(i + 1) * P, j * P:(j + 1) * P].flatten(2).any(-1)
    return out


def no_hooks_left(model: torch.nn.Module) -> bool:
    """No hook on any module, and torch.nn.functional's SDPA is the original builtin again."""
    unpatched = torch.nn.functional.scaled_dot_product_attention is torch._C._nn.scaled_dot_product_attention
    return unpatched and all(not (m._forward_hooks or m._forward_pre_hooks) for m in model.modules())


def mode_stack_empty() -> bool:
    return torch._C._len_torch_function_stack() == 0


def oracle_key_mask(tok: torch.Tensor, rows: int, n_keys: int, *, prefix=0, suffix=0, global_end=0,
                    order="bs") -> torch.Tensor:
    """Test oracle for which keys are dynamic patches, built token by token (independent of maskattn)."""
    B, S = tok.shape[:2]
    frames = {}
    for b in range(B):
        for s in range(S):
            frames[b, s] = [False] * prefix + tok[b, s].flatten().tolist() + [False] * suffix
    T = prefix + tok[0, 0].numel() + suffix
    if rows == B * S and n_keys == T:
        pairs = [(b, s) for b in range(B) for s in range(S)] if order == "bs" else [(b, s) for s in range(S) for b in range(B)]
        return torch.tensor([frames[p] for p in pairs])
    assert rows == B and n_keys == S * T + global_end, (rows, n_keys, B, S, T)
    return torch.tensor([sum((frames[b, s] for s in range(S)), []) + [False] * global_end for b in range(B)])


class WeightSpy(torch.overrides.TorchFunctionMode):
    """Sees each SDPA / softmax *after* maskattn masked it; records the largest weight on oracle-dynamic keys.

    ``oracle(rows, n_keys)`` returns the (rows, n_keys) bool mask of dynamic keys for a call.
    """

    SDPA = (torch.nn.functional.scaled_dot_product_attention, torch._C._nn.scaled_dot_product_attention)
    SOFTMAX = (torch.Tensor.softmax, torch.softmax, torch.nn.functional.softmax)

    def __init__(self, oracle):
        super().__init__()
        self.oracle, self.max_on_dynamic, self.calls = oracle, [], 0

    def __enter__(self):
        # Entered inside a block, the spy would sit above maskattn's mode: it would see the calls *before* they are
        # masked, and its own softmax would be masked for it. It must be outside, to see what the kernel gets.
        from maskattn.masking import state

        assert not state.sessions(), "enter the WeightSpy outside the mask_dynamic block"
        self._watch_flex()
        return super().__enter__()

    def __exit__(self, *exc):
        from torch.nn.attention import flex_attention as fa

        fa.flex_attention = self._flex
        return super().__exit__(*exc)

    def _watch_flex(self):
        """flex_attention is no torch function a mode sees: wrap it while the spy is entered, and recompute
        the weights from what it is handed (q, k and the block mask's own mask_mod, evaluated densely)."""
        from torch.nn.attention import flex_attention as fa

        self._flex = original = fa.flex_attention

        def spied(q, k, v, *args, block_mask=None, scale=None, **kwargs):
            self._inside_flex = True  # its eager implementation's ops, and the spy's own, are no attention calls
            try:
                out = original(q, k, v, *args, block_mask=block_mask, scale=scale, **kwargs)
                logits = (q.float() @ k.float().transpose(-2, -1)) * (scale or 1 / q.shape[-1] ** 0.5)
                if block_mask is not None:
                    keep = fa.create_mask(block_mask.mask_mod, q.shape[0], 1, q.shape[-2], k.shape[-2], q.device)
                    logits = logits.masked_fill(~keep, float("-inf"))
                self._record(logits.softmax(-1))
            finally:
                self._inside_flex = False
            return out

        fa.flex_attention = spied

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if getattr(self, "_inside_flex", False):
            return out
        if func in self.SDPA:
            q, k = args[0], args[1]
            mask = kwargs.get("attn_mask", args[3] if len(args) > 3 else None)
            scale = kwargs.get("scale") or 1 / q.shape[-1] ** 0.5
            logits = (q.float() @ k.float().transpose(-2, -1)) * scale
            if mask is not None:
                logits = logits.masked_fill(~mask, float("-inf")) if mask.dtype == torch.bool else logits + mask.float()
            self._record(logits.softmax(-1))
        elif func in self.SOFTMAX:
            self._record(out)
        return out

    def _record(self, w):
        self.calls += 1
        km = self.oracle(w.shape[0], w.shape[-1])
        on = w.detach().masked_select(km.view(w.shape[0], *([1] * (w.ndim - 2)), w.shape[-1]).expand_as(w))
        if on.numel():
            self.max_on_dynamic.append(float(on.max()))


def masked_twin_runs(model, masks, run, inputs, changed, spy, **mask_kw):
    """``run(inputs)`` (seen by ``spy``) and ``run(changed)`` inside one mask_dynamic block, then both again
    without it — the masked pair for the guarantee, the plain pair for its twin."""
    from maskattn import mask_dynamic

    with torch.no_grad():
        with spy, mask_dynamic(model, masks, **mask_kw) as session:
            a = run(inputs)
        with mask_dynamic(model, masks, **mask_kw):
            b = run(changed)
        plain_a, plain_b = run(inputs), run(changed)
    return session, a, b, plain_a, plain_b


def synth_clip(folder, frames: int = 10, size=(48, 64)):
    """A ``maskattn synth`` clip of ``frames`` frames at ``size`` in ``folder/s`` and its prior in ``folder/p`` (through
    the CLI, as a user makes them); returns ``folder``. Its frames: ``folder/s/frames``; masks: ``folder/p/<mode>``."""
    from pathlib import Path

    from maskattn.cli.main import main

    folder = Path(folder)
    assert main(["synth", "--out", str(folder / "s"), "--num-frames", str(frames), "--size", *map(str, size)]) == 0
    assert main(["prior", "--instances", str(folder / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(folder / "s" / "onsets.json"), "--out", str(folder / "p")]) == 0
    return folder
