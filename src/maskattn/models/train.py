"""Train ``LearnedReconstructor`` on static synthetic clips: ``python -m maskattn.models.train --out FILE``.

Deterministic from ``--seed`` on a given machine and thread count: torch's generator, the data stream
(clip k of the run is ``static_clip((TRAIN, seed, k))``, ``maskattn.models.data``) and the order of the
pool are all seeded, and ``torch.use_deterministic_algorithms(True)`` is on. Losses: ``maskattn.models.losses``.
AdamW, linear warm-up then cosine decay, gradient clipping at 1. Writes the weights (safetensors,
atomically; the training record — command, seeds, steps, time, final losses — in its metadata), and
beside them ``<out>.loss.png`` (the loss curves) and ``<out>.loss.json``.

``--eval-every N`` scores the model on held-out clips every N steps (``maskattn.models.evaluate`` on
``--eval-clips`` clips of the held-out stream; no training data, no effect on the weights: it runs under
``no_grad`` and draws from no training generator), prints a line per evaluation, stores them in the
``.loss.json`` and draws them under the losses — AbsRel beside the constant-depth floor, the rotation
error beside predicting no rotation.

``--collapse-below F`` (default 0.05; 0: off) stops a run whose camera head has collapsed to a constant:
at every held-out evaluation after the warm-up, when the predicted poses vary by less than F of what the
true ones do (``maskattn.models.evaluate.collapsed``: rotation vectors and translation directions across
the held-out frames), the run stops, writes the weights as they stand to ``<out>.collapsed.safetensors``
(never to ``out``) with its loss files (``<out>.collapsed.loss.json`` / ``.png``), and says so (``MaskAttnError``; exit status 2).

``--motion-scale K`` multiplies the clips' camera motion per frame (``static_clip``'s ``motion_scale``: a
walk's step, turn and drift, a rotation's rate; the same draws), for the training clips and the held-out
checks alike; the record keeps it and ``maskattn.models.evaluate`` scores the weights at it.

``--checkpoint-every N`` writes ``<out>.step<N>.ckpt`` every N steps (the weights, AdamW's state, the pool's
sampler state, the losses and held-out checks so far, the run's settings); ``--resume FILE`` goes on from
one with the same settings and gives the weights an uninterrupted run gives (on the same machine and
thread count, as the determinism above) (tests/test_learned_training.py),
so a run of hours can be done in parts. A checkpoint of other settings is refused, naming them.

Why one file: the loop, its checkpoints, the held-out checks and the collapse stop share one state (step, sampler,
generator, losses) whose every part must be saved and restored together for a resume to be bit-identical.

``--threads`` defaults to 1: on a shared 2-core machine two intra-op threads lose to one (a loaded
core stalls every parallel region at its barrier; measured 2.3 vs 4.0 steps/s beside two busy
processes, 5.0 vs 5.2 on an idle machine).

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


def _num(v: float, unit: str = "") -> str:
    """``v`` for a progress line ("–" where undefined)."""
    return "–" if not math.isfinite(v) else f"{v:.3g}{unit}"


def _lr(step: int, steps: int, peak: float, warmup: int) -> float:
    if step < warmup:
        return peak * (step + 1) / warmup
    u = (step - warmup) / max(steps - warmup, 1)
    return peak * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * u)))


def _plot(path: Path, history: dict, evals: list | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if evals:
        fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
        at = [e["step"] for e in evals]
        ax2.plot(at, [e["abs_rel"] for e in evals], "o-", label="held-out AbsRel")
        ax2.plot(at, [e["abs_rel_constant"] for e in evals], "--", label="AbsRel constant depth")
        ax2.set_ylabel("AbsRel")
        ax3 = ax2.twinx()
        ax3.plot(at, [e["rot_deg"] for e in evals], "s-", color="C3", label="rot°")
        ax3.plot(at, [e["rot_deg_identity"] for e in evals], ":", color="C3", label="rot° no rotation")
        ax3.set_ylabel("rotation error °")
        ax2.legend(loc="upper left", fontsize=8)
        ax3.legend(loc="upper right", fontsize=8)
        ax2.grid(alpha=0.3)
        ax2.set_xlabel("step")
    else:
        fig, ax = plt.subplots(figsize=(7, 4))
    steps = np.arange(1, len(history["total"]) + 1)
    k = max(1, len(steps) // 100)
    for name, values in history.items():
        v = np.convolve(values, np.ones(k) / k, mode="valid")  # running mean over k steps
        ax.plot(steps[k - 1:], v, label=name, lw=2 if name == "total" else 1)
    ax.set_yscale("symlog", linthresh=1e-2)
    if not evals:
        ax.set_xlabel("step")
    ax.set_ylabel(f"loss (running mean of {k})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def train(out, *, steps: int, seed: int = 0, batch_size: int = 4, frames: int = 4, size=(48, 64), lr: float = 5e-4,
          pool: int = 0, warmup: int = 100, config: LearnedConfig | None = None, threads: int | None = 1,
          eval_every: int = 0, eval_clips: int = 16, progress: bool = True, command: str | None = None,
          collapse_below: float = 0.05, checkpoint_every: int = 0, resume=None, motion_scale: float = 1.0,
          direction: float = 0.0) -> dict:
    """Train, write ``out`` (+ ``.loss.png``, ``.loss.json``) and return the training record."""
    from tqdm import tqdm

    from maskattn.models.evaluate import evaluate

    if (steps < 1 or batch_size < 1 or frames < 2 or pool < 0 or eval_every < 0 or eval_clips < 1
            or not math.isfinite(collapse_below) or collapse_below < 0 or checkpoint_every < 0
            or not math.isfinite(motion_scale) or motion_scale <= 0):
        raise MaskAttnError("steps ≥ 1, batch ≥ 1, frames ≥ 2, pool ≥ 0, eval-every ≥ 0, eval-clips ≥ 1, "
                            "collapse-below ≥ 0, checkpoint-every ≥ 0, motion-scale > 0",
                            got=f"steps={steps}, batch={batch_size}, frames={frames}, pool={pool}, "
                                f"eval-every={eval_every}, eval-clips={eval_clips}, collapse-below={collapse_below}, "
                                f"checkpoint-every={checkpoint_every}, motion-scale={motion_scale}")
    out = Path(out)
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _train(out, steps, seed, batch_size, frames, size, lr, pool, warmup, config, eval_every, eval_clips,
                      progress, command, tqdm, evaluate, collapse_below, checkpoint_every, resume, motion_scale,
                      direction)
    finally:
        torch.set_num_threads(before)  # a caller's (a test process's) thread count is left as it was


def _train(out, steps, seed, batch_size, frames, size, lr, pool, warmup, config, eval_every, eval_clips, progress,
           command, tqdm, evaluate, collapse_below, checkpoint_every=0, resume=None, motion_scale=1.0,
           direction=0.0) -> dict:
    from maskattn.models.evaluate import collapsed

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
    history = {k: [] for k in list(WEIGHTS) + (["direction"] if direction else []) + ["total"]}
    evals: list = []
    # what a checkpoint must share with this run for the resumed run to be the uninterrupted one
    settings = {"seed": seed, "steps": steps, "batch": batch_size, "frames": frames, "size": list(size), "lr": lr,
                "pool": pool, "warmup": warmup, "config": config.as_dict(), "eval_every": eval_every,
                "eval_clips": eval_clips, "collapse_below": collapse_below, "motion_scale": motion_scale}
    if direction:  # only when on: checkpoints of earlier runs keep resuming
        settings["direction"] = direction
    first, spent = 0, 0.0
    if resume is not None:
        first, spent = _resume(Path(resume), settings, model, opt, rng, history, evals)
    start = time.time() - spent
    stopped = None
    warm = min(warmup, max(steps // 10, 1))
    bar = tqdm(range(first, steps), disable=not progress, dynamic_ncols=True, mininterval=2.0)
    for step in bar:
        if pool:
            picks = rng.integers(pool, size=batch_size)
            missing = [int(k) for k in picks if int(k) not in cache]
            for k in missing:
                cache[k] = batch([(TRAIN, seed, k)], frames, size, motion_scale=motion_scale)
            parts = [cache[int(k)] for k in picks]
            data = tuple(torch.cat(t) for t in zip(*parts))
        else:
            data = batch([(TRAIN, seed, step * batch_size + i) for i in range(batch_size)], frames, size,
                         motion_scale=motion_scale)
        images, depth, cam, focal = data
        for g in opt.param_groups:
            g["lr"] = _lr(step, steps, lr, warm)
        terms = losses(model(images), depth, cam, focal, direction=direction)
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
        if eval_every and ((step + 1) % eval_every == 0 or step + 1 == steps):
            row = evaluate(model, clips=eval_clips, frames=frames, size=size, motion_scale=motion_scale)["all"]
            model.train()
            # no ATE (2-frame clips, no walk clip among them): None in the file, "–" on screen; never NaN
            evals.append({"step": step + 1, **{k: (round(v, 5) if math.isfinite(v) else None)
                                               for k, v in row.items() if k != "clips"}})
            ate = "–" if not math.isfinite(row["ate_pct"]) else f"{row['ate_pct']:.1f} %"
            bar.write(f"step {step + 1}: held-out AbsRel {row['abs_rel']:.3f} (constant depth {row['abs_rel_constant']:.3f}), "
                      f"rot {row['rot_deg']:.2f}° (no rotation {row['rot_deg_identity']:.2f}°), ATE {ate} of path, "
                      f"trans dir {_num(row['trans_dir_deg'], '°')} (mean direction {_num(row['trans_dir_deg_mean'], '°')}), "
                      f"spread rot {_num(row['rot_spread'])} / trans {_num(row['trans_spread'])}, "
                      f"loss {np.mean(history['total'][-eval_every:]):.3f}, {time.time() - start:.0f} s")
            if collapse_below > 0 and step + 1 > warm and collapsed(row, collapse_below):
                spread = ", ".join(f"{k.split('_')[0]} {row[k]:.3g}" for k in ("rot_spread", "trans_spread")
                                   if math.isfinite(row[k]))
                stopped = (f"the camera head predicts a constant at step {step + 1}: its poses vary by {spread} of "
                           f"what the true ones do on {eval_clips} held-out clips (below {collapse_below:g})")
                bar.write("stopped: " + stopped)
                break
        if checkpoint_every and (step + 1) % checkpoint_every == 0 and step + 1 < steps:
            _checkpoint(out, step + 1, settings, model, opt, rng, history, evals, time.time() - start)
    bar.close()
    seconds = time.time() - start
    tail = max(1, min(100, steps // 10))
    record = {"command": command, "resumed_from": None if resume is None else str(resume), "seed": seed,
              "steps": steps, "batch": batch_size, "frames": frames, "size": list(size), "motion_scale": motion_scale,
              "lr": lr, "pool": pool, "warmup": warmup, "threads": torch.get_num_threads(),
              "collapse_below": collapse_below,
              "seconds": round(seconds, 1), "steps_per_second": round(len(history["total"]) / seconds, 3),
              "data": f"static_clip(({TRAIN}, {seed}, k)) for k in " + (f"range({pool})" if pool else f"range({steps * batch_size})"),
              "final_losses": {k: round(float(np.mean(v[-tail:])), 5) for k, v in history.items()},
              "eval_every": eval_every, "eval_clips": eval_clips, "held_out": evals[-1] if evals else None,
              "torch": torch.__version__}
    if stopped:
        record.update(stopped=stopped, steps_done=len(history["total"]))
        out = out.with_suffix(".collapsed.safetensors")
    model.eval()
    save_learned(model, out, record)
    with atomic_path(out.with_suffix(".loss.json")) as tmp:
        tmp.write_text(json.dumps({"record": record, "history": history, "evals": evals}))
    _plot(out.with_suffix(".loss.png"), history, evals)
    if stopped:
        raise MaskAttnError("a camera head whose poses follow the frames (see --collapse-below)", got=stopped,
                            fix=f"the weights as they stand are in {out}; try a lower --lr, a longer --warmup, "
                                "more camera motion or a higher --size (maskattn/models/MODEL.md)")
    return record


CHECKPOINT_FORMAT = "maskattn-learned-train-2"  # a safetensors file: tensors, and the rest as JSON in its metadata


def checkpoint_path(out, step: int) -> Path:
    """``<out>.step<step>.ckpt`` beside the weights file ``out``."""
    out = Path(out)
    return out.with_name(f"{out.stem}.step{step}.ckpt")


def write_checkpoint(path, state: dict) -> None:
    """``state`` (``_checkpoint``'s dict) as one safetensors file, atomically: the model's and the optimiser's tensors
    and torch's RNG state as tensors, every other value as JSON in the file's metadata — nothing a reader unpickles.

    >>> import tempfile, torch
    >>> opt = torch.optim.AdamW([torch.nn.Parameter(torch.ones(2))])
    >>> state = {"format": CHECKPOINT_FORMAT, "step": 3, "model": {"w": torch.ones(2)}, "optimizer": opt.state_dict(),
    ...          "torch_rng": torch.get_rng_state(), "seconds": 1.5, "settings": "{}", "rng": "{}", "history": "{}",
    ...          "evals": "[]"}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     write_checkpoint(f"{d}/c.ckpt", state)
    ...     back = read_checkpoint(f"{d}/c.ckpt")
    >>> back["step"], back["seconds"], torch.equal(back["model"]["w"], state["model"]["w"])
    (3, 1.5, True)
    """
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().contiguous().clone() for k, v in state["model"].items()}
    scalars: dict = {}
    for idx, entry in state["optimizer"]["state"].items():
        for k, v in entry.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optimizer.{idx}.{k}"] = v.detach().contiguous().clone()
            else:
                scalars.setdefault(str(idx), {})[k] = v
    tensors["torch_rng"] = state["torch_rng"].clone()
    meta = {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in state.items()
            if k not in ("model", "optimizer", "torch_rng")}
    meta["optimizer_groups"] = json.dumps(state["optimizer"]["param_groups"])
    meta["optimizer_scalars"] = json.dumps(scalars)
    meta["optimizer_state"] = json.dumps(sorted(str(i) for i in state["optimizer"]["state"]))
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def read_checkpoint(path) -> dict:
    """What ``write_checkpoint`` wrote, as ``_checkpoint``'s dict (``ValueError`` / ``OSError`` on anything else)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"format {meta.get('format')!r}")
    scalars = json.loads(meta["optimizer_scalars"])
    opt_state = {}
    for idx in json.loads(meta["optimizer_state"]):
        entry = {k.split(".", 2)[2]: v for k, v in tensors.items() if k.startswith(f"optimizer.{idx}.")}
        entry.update(scalars.get(idx, {}))
        opt_state[int(idx)] = entry
    state = {k: v for k, v in meta.items() if k not in ("optimizer_groups", "optimizer_scalars", "optimizer_state")}
    state["step"], state["seconds"] = int(json.loads(state["step"])), float(json.loads(state["seconds"]))
    state["model"] = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    state["optimizer"] = {"state": opt_state, "param_groups": json.loads(meta["optimizer_groups"])}
    state["torch_rng"] = tensors["torch_rng"]
    return state


def _checkpoint(out, step, settings, model, opt, rng, history, evals, seconds) -> None:
    """Everything the next step reads, written atomically as one safetensors file (``write_checkpoint``)."""
    write_checkpoint(checkpoint_path(out, step), {
        "format": CHECKPOINT_FORMAT, "step": step, "settings": json.dumps(settings, sort_keys=True),
        "model": model.state_dict(), "optimizer": opt.state_dict(), "rng": json.dumps(rng.bit_generator.state),
        "torch_rng": torch.get_rng_state(), "history": json.dumps(history), "evals": json.dumps(evals),
        "seconds": seconds})


def _resume(path: Path, settings, model, opt, rng, history, evals) -> tuple[int, float]:
    """Load ``path`` into the fresh run's objects; (first step to run, seconds spent before)."""
    try:
        state, ok = read_checkpoint(path), True
    except Exception as err:  # noqa: BLE001 — any unreadable file is the same refusal
        state, ok = None, False
        why = f"{type(err).__name__}: {err}"
    if not ok:
        raise MaskAttnError(f"a checkpoint written by --checkpoint-every ({CHECKPOINT_FORMAT})", got=f"{path}: {why}",
                            fix="pass a <out>.step<N>.ckpt file of this run")
    theirs = json.loads(state["settings"])
    differ = {k: (theirs.get(k), v) for k, v in json.loads(json.dumps(settings, sort_keys=True)).items()
              if theirs.get(k) != v}
    if differ:
        raise MaskAttnError("a checkpoint of a run with these settings",
                            got=f"{path} differs in " + ", ".join(f"{k} (checkpoint {a!r}, now {b!r})"
                                                                 for k, (a, b) in differ.items()),
                            fix="resume with the checkpoint's settings (its run's command)")
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    rng.bit_generator.state = json.loads(state["rng"])
    torch.set_rng_state(state["torch_rng"])
    for k, v in json.loads(state["history"]).items():
        history[k].extend(v)
    evals.extend(json.loads(state["evals"]))
    return int(state["step"]), float(state["seconds"])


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
    p.add_argument("--warmup", type=int, default=100, help="linear warm-up steps (at most a tenth of --steps)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1: see above)")
    p.add_argument("--eval-every", type=int, default=0, help="score held-out clips every N steps (0: never)")
    p.add_argument("--eval-clips", type=int, default=16)
    p.add_argument("--collapse-below", type=float, default=0.05,
                   help="stop when the held-out poses vary by less than this share of the truth's (0: never)")
    p.add_argument("--motion-scale", type=float, default=1.0,
                   help="multiply the clips' camera motion per frame (wider baselines; held-out checks use it too)")
    p.add_argument("--direction-loss", type=float, default=0.0,
                   help="weight of a 1 − cos loss on the translation direction beside the L1 (0: off, as learned-v2)")
    p.add_argument("--camera-head", choices=("pooled", "compare", "compare-embed", "compare-gated", "compare-grid"),
                   default="pooled",
                   help="pooled: camera token + mean patch token (learned-v2); compare: + every frame's patch tokens "
                        "attending to frame 0's; compare-embed: the same on the patch embeddings; compare-gated: + flows pooled by "
                        "gates of the final tokens; compare-grid: compare-embed + a conv over the flow grid and the "
                        "detached inverse depth (LearnedConfig.camera_head)")
    p.add_argument("--checkpoint-every", type=int, default=0, help="write <out>.step<N>.ckpt every N steps (0: never)")
    p.add_argument("--resume", default=None, help="a .ckpt of this run (same settings) to go on from")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not args.out.endswith(".safetensors"):
        p.error(f"--out must end in .safetensors; got {args.out!r}")
    try:
        record = train(args.out, steps=args.steps, seed=args.seed, batch_size=args.batch, frames=args.frames,
                       size=args.size, lr=args.lr, pool=args.pool, warmup=args.warmup, threads=args.threads,
                       eval_every=args.eval_every, eval_clips=args.eval_clips, progress=not args.no_progress,
                       collapse_below=args.collapse_below, checkpoint_every=args.checkpoint_every, resume=args.resume,
                       motion_scale=args.motion_scale, direction=args.direction_loss, config=LearnedConfig(camera_head=args.camera_head),
                       command="python -m maskattn.models.train " + " ".join(sys.argv[1:] if argv is None else argv))
    except MaskAttnError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
