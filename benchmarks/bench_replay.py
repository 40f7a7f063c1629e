"""What a masked forward of a small research-style model costs: followed op by op, replayed, and unmasked.

Two models (issue 35's small research-style model, launch-bound):

- ``patterns``: the attention-patterns test model (a patch embedding, frame attention with the heads folded into the
  batch, global attention; 4 frames of 3×3 patches, width 16; 2 attention calls): a forward of well under a
  millisecond, so what a block costs per forward dominates;
- ``research``: the same arrangement at a research model's scale (4 frames of 128², patch 16 — 64 tokens a frame —,
  width 128, 2 heads, pre-norm blocks with their MLP inside each attention module; 4 attention calls): an 8–15 ms
  unmasked forward, as issue 35 measured.

Each row is the median of ``--rounds`` forwards after a warm-up, one torch thread, interleaved so that the machine's
load falls on every row alike:

- ``unmasked``: the model alone;
- ``followed``: ``mask_dynamic(..., replay=False)``: every op's origins followed (the first forward of any geometry);
- ``replayed``: a block whose forwards replay the recorded key ids (the watcher's mode runs only inside attention
  modules whose calls do not all come through ``F.scaled_dot_product_attention``: none here, ``sdpa_door``);
- ``replayed, new block each forward``: what a pipeline pays per chunk (a block per chunk, one forward each);
- ``replayed, watched``: as ``in an open block`` with the mode entered inside every attention module (what replay
  cost before ``sdpa_door``: its ``free_now`` made to say no), for the comparison on the same machine and load.

The last column of the ``replayed, in an open block`` row is what each attention call costs the replayed forward
((replayed − unmasked) ÷ the attention calls of one forward, counted by the block): the target is ≤ 20 µs idle.

    python benchmarks/bench_replay.py --rounds 50
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))  # this tree's maskattn, not an installed one
from torch import nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from maskattn import mask_dynamic  # noqa: E402
from maskattn.masking import sdpa_door  # noqa: E402
from tests.test_attention_patterns import PATTERNS, Frames, _case  # noqa: E402


class Block(nn.Module):
    """Pre-norm attention (heads folded into the batch, SDPA) and an MLP, on (R, N, C) tokens."""

    def __init__(self, C: int, heads: int):
        super().__init__()
        self.heads, self.n1, self.n2 = heads, nn.LayerNorm(C), nn.LayerNorm(C)
        self.qkv, self.proj = nn.Linear(C, 3 * C), nn.Linear(C, C)
        self.mlp = nn.Sequential(nn.Linear(C, 4 * C), nn.GELU(), nn.Linear(4 * C, C))

    def forward(self, x):
        R, N, C = x.shape
        q, k, v = self.qkv(self.n1(x)).reshape(R, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = (t.reshape(R * self.heads, N, C // self.heads) for t in (q, k, v))
        o = F.scaled_dot_product_attention(q, k, v).reshape(R, self.heads, N, C // self.heads)
        x = x + self.proj(o.transpose(1, 2).reshape(R, N, C))
        return x + self.mlp(self.n2(x))


class Research(nn.Module):
    """Patch embedding, then (frame attention, global attention) twice: 4 attention calls; (B, S, N, C) out."""

    def __init__(self, C: int = 128, heads: int = 2, patch: int = 16):
        super().__init__()
        torch.manual_seed(0)
        self.embed = nn.Conv2d(3, C, patch, patch)
        self.blocks = nn.ModuleList(Block(C, heads) for _ in range(4))

    def forward(self, images):
        B, S = images.shape[:2]
        t = self.embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)  # (B·S, N, C)
        N, C = t.shape[1:]
        for i, block in enumerate(self.blocks):
            t = block(t) if i % 2 == 0 else block(t.reshape(B, S * N, C)).reshape(B * S, N, C)
        return t.reshape(B, S, N, C)


def _research_case(S: int = 4, size: int = 128):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, S, 3, size, size, generator=g)
    masks = torch.zeros(1, S, size, size, dtype=torch.bool)
    for s in range(S):  # a hand-sized dynamic region moving across the frames
        masks[0, s, 30 + 4 * s:70 + 4 * s, 20 + 6 * s:60 + 6 * s] = True
    return images, masks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=50)
    p.add_argument("--model", choices=("patterns", "research", "both"), default="both")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, load {os.getloadavg()[0]:.1f}, "
          f"{args.rounds} rounds, 1 thread")
    if args.model in ("patterns", "both"):
        _rows("patterns", Frames(PATTERNS["heads folded, SDPA"]()).eval(), *_case(B=1, S=4), args.rounds)
    if args.model in ("research", "both"):
        _rows("research", Research().eval(), *_research_case(), args.rounds)
    return 0


def _rows(name, model, images, masks, rounds: int) -> None:
    times = {k: [] for k in ("unmasked", "followed", "replayed, a block per forward", "replayed, in an open block",
                             "replayed, watched, in an open block")}

    def timed(row, fn):
        t = time.perf_counter()
        fn()
        times[row].append(time.perf_counter() - t)

    with torch.no_grad():
        with mask_dynamic(model, masks) as first:
            model(images)  # records this geometry
    calls = sum(row["calls"] for row in first.report())  # attention calls of one forward
    with torch.no_grad():
        for _ in range(rounds + 3):  # the rows interleaved, so the machine's load falls on each alike
            timed("unmasked", lambda: model(images))
            with mask_dynamic(model, masks, replay=False):
                timed("followed", lambda: model(images))

            def block_per_forward():
                with mask_dynamic(model, masks):
                    model(images)

            timed("replayed, a block per forward", block_per_forward)
            with mask_dynamic(model, masks):
                model(images)
                timed("replayed, in an open block", lambda: model(images))
            free_now, sdpa_door.free_now = sdpa_door.free_now, lambda: False
            try:
                with mask_dynamic(model, masks):
                    model(images)
                    timed("replayed, watched, in an open block", lambda: model(images))
            finally:
                sdpa_door.free_now = free_now
    base = statistics.median(times["unmasked"][3:])
    for k, v in times.items():
        m = statistics.median(v[3:])
        per_call = f" {(m - base) / calls * 1e6:.0f} µs per attention call ({calls}) |" if k.endswith("open block") else ""
        print(f"| {name} | {k} | {m * 1e3:.2f} ms | {m / base:.2f}x |{per_call}")


if __name__ == "__main__":
    sys.exit(main())
