"""Train ``LearnedReconstructor`` on static synthetic clips: ``python -m maskattn.models.train --out FILE``.

Deterministic from ``--seed`` on a given machine and thread count: torch's generator, the data stream
(clip k of the run is ``static_clip((TRAIN, seed, k))``, ``maskattn.models.data``) and the order of the
pool are all seeded, and ``torch.use_deterministic_algorithms(True)`` is on. Losses: ``maskattn.models.losses``.
AdamW, linear warm-up then cosine decay, gradient clipping at 1. Writes the weights (safetensors,
atomically; the training record — command, seeds, steps, time, final losses — in its metadata), and
beside them ``<out>.loss.png`` (the loss curves) and ``<out>.loss.json``.

``--pool N`` renders N clips once and samples batches from them (rendering costs about as much as a
training step on 2 cores); ``--pool 0`` renders a fresh clip for every sample.

Example (a few steps; the real run is in ``maskattn/models/MODEL.md``)::

    python -m maskattn.models.train --out /tmp/w.safetensors --steps 20 --seed 0
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError
from maskattn.models.checkpoint import save_learned
from maskattn.models.data import TRAIN, batch
from maskattn.models.learned import LearnedConfig, LearnedReconstructor
from maskattn.models.losses import WEIGHTS, losses

__all__ = ["train", "main"]


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"HxW, e.g. 64x80; got {text!r}") from None
    return h, w


def _lr(step: int, steps: int, peak: float, warmup: int) -> float:
    if step < warmup:
        return peak * (step + 1) / warmup
    u = (step - warmup) / max(steps - warmup, 1)
    return peak * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * u)))


def _plot(path: Path, history: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    steps = np.arange(1, len(history["total"]) + 1)
    k = max(1, len(steps) // 100)
    for name, values in history.items():
        v = np.convolve(values, np.ones(k) / k, mode="valid")  # running mean over k steps
        ax.plot(steps[k - 1:], v, label=name, lw=2 if name == "total" else 1)
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.set_xlabel("step")
    ax.set_ylabel(f"loss (running mean of {k})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def train(out, *, steps: int, seed: int = 0, batch_size: int = 4, frames: int = 4, size=(48, 64), lr: float = 5e-4,
          pool: int = 0, warmup: int = 100, config: LearnedConfig | None = None, threads: int | None = None,
          progress: bool = True, command: str | None = None) -> dict:
    """Train, write ``out`` (+ ``.loss.png``, ``.loss.json``) and return the training record."""
    from tqdm import tqdm

    if steps < 1 or batch_size < 1 or frames < 2 or pool < 0:
        raise MaskAttnError("steps ≥ 1, batch ≥ 1, frames ≥ 2, pool ≥ 0",
                            got=f"steps={steps}, batch={batch_size}, frames={frames}, pool={pool}")
    out = Path(out)
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(np.random.SeedSequence([TRAIN, seed, 2 ** 31]))  # the sampling order of the pool
    config = config or LearnedConfig()
    model = LearnedReconstructor(config, seed=seed).train()
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embed" not in n and "special" not in n]
    other = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embed" not in n and "special" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.05}, {"params": other, "weight_decay": 0.0}],
                            lr=lr, betas=(0.9, 0.95))
    cache: dict = {}
    history = {k: [] for k in list(WEIGHTS) + ["total"]}
    start = time.time()
    bar = tqdm(range(steps), disable=not progress, dynamic_ncols=True, mininterval=2.0)
    for step in bar:
        if pool:
            picks = rng.integers(pool, size=batch_size)
            missing = [int(k) for k in picks if int(k) not in cache]
            for k in missing:
                cache[k] = batch([(TRAIN, seed, k)], frames, size)
            parts = [cache[int(k)] for k in picks]
            data = tuple(torch.cat(t) for t in zip(*parts))
        else:
            data = batch([(TRAIN, seed, step * batch_size + i) for i in range(batch_size)], frames, size)
        images, depth, cam, focal = data
        for g in opt.param_groups:
            g["lr"] = _lr(step, steps, lr, min(warmup, max(steps // 10, 1)))
        terms = losses(model(images), depth, cam, focal)
        if not torch.isfinite(terms["total"]):
            raise MaskAttnError("finite losses", got=f"{ {k: float(v) for k, v in terms.items()} } at step {step}",
                                fix="lower --lr")
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        for k, v in terms.items():
            history[k].append(float(v.detach()))
        if step % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(history['total'][-50:]):.3f}",
                            depth=f"{np.mean(history['depth'][-50:]):.3f}", t=f"{np.mean(history['translation'][-50:]):.3f}")
    seconds = time.time() - start
    tail = max(1, min(100, steps // 10))
    record = {"command": command, "seed": seed, "steps": steps, "batch": batch_size, "frames": frames,
              "size": list(size), "lr": lr, "pool": pool, "warmup": warmup, "threads": torch.get_num_threads(),
              "seconds": round(seconds, 1), "steps_per_second": round(steps / seconds, 3),
              "data": f"static_clip(({TRAIN}, {seed}, k)) for k in " + (f"range({pool})" if pool else f"range({steps * batch_size})"),
              "final_losses": {k: round(float(np.mean(v[-tail:])), 5) for k, v in history.items()},
              "torch": torch.__version__}
    model.eval()
    save_learned(model, out, record)
    with atomic_path(out.with_suffix(".loss.json")) as tmp:
        tmp.write_text(json.dumps({"record": record, "history": history}))
    _plot(out.with_suffix(".loss.png"), history)
    return record


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m maskattn.models.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="weights file to write (.safetensors)")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--size", type=_size, default=(48, 64), help="HxW (multiples of the patch size 8)")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--pool", type=int, default=2000, help="render this many clips once and sample from them (0: fresh clips)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not args.out.endswith(".safetensors"):
        p.error(f"--out must end in .safetensors; got {args.out!r}")
    try:
        record = train(args.out, steps=args.steps, seed=args.seed, batch_size=args.batch, frames=args.frames,
                       size=args.size, lr=args.lr, pool=args.pool, threads=args.threads, progress=not args.no_progress,
                       command="python -m maskattn.models.train " + " ".join(sys.argv[1:] if argv is None else argv))
    except MaskAttnError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
