"""What a masked forward of a small research-style model costs: followed op by op, replayed, and unmasked.

The model is the one of issue 35 (4 attention calls, launch-bound): a patch embedding, frame attention with the
heads folded into the batch, global attention. Each row is the median of ``--rounds`` forwards after a warm-up,
one torch thread, interleaved so that the machine's load falls on every row alike:

- ``unmasked``: the model alone;
- ``followed``: ``mask_dynamic(..., replay=False)``: every op's origins followed (the first forward of any geometry);
- ``replayed``: a block whose forwards replay the recorded key ids (the watcher runs only inside attention modules);
- ``replayed, new block each forward``: what a pipeline pays per chunk (a block per chunk, one forward each).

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
from maskattn import mask_dynamic  # noqa: E402
from tests.test_attention_patterns import PATTERNS, Frames, _case  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=50)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = Frames(PATTERNS["heads folded, SDPA"]()).eval()
    images, masks = _case(B=1, S=4)
    times = {k: [] for k in ("unmasked", "followed", "replayed, a block per forward", "replayed, in an open block")}

    def timed(row, fn):
        t = time.perf_counter()
        fn()
        times[row].append(time.perf_counter() - t)

    with torch.no_grad():
        with mask_dynamic(model, masks):
            model(images)  # records this geometry
        for _ in range(args.rounds + 3):  # the rows interleaved, so the machine's load falls on each alike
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
    base = statistics.median(times["unmasked"][3:])
    print(f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, load {os.getloadavg()[0]:.1f}, "
          f"{args.rounds} rounds, 1 thread")
    for k, v in times.items():
        m = statistics.median(v[3:])
        print(f"| {k} | {m * 1e3:.2f} ms | {m / base:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
