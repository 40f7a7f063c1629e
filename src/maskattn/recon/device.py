"""Where a network runs and in which precision: ``--device`` and ``--precision`` resolved once, used everywhere.

``resolve("auto", "auto")`` gives CUDA when this process has it, else the CPU; precision ``auto`` is
float32 on the CPU and, on CUDA, bfloat16 where the GPU supports it (compute capability >= 8) else
float16 — what the VGGT and π³ demos do. A ``Placement`` then moves a model there once
(``prepare``), moves each chunk's inputs once (``inputs``), runs the forward under autocast
(``autocast``) and brings outputs back to the CPU, bf16 / fp16 widened to float32 and float64 kept
(``to_host``), so a chunk file holds the same dtypes whatever the device and precision.

What enters a chunk's identity (``Placement.identity``): the precision and the device *type*. The
precision changes results by far more than rounding; CPU and CUDA float32 differ beyond the last bits
too (cuDNN's convolutions use TF32 on Ampere and later by default), so a resumed run never mixes
chunks of either kind. The device index does not enter: ``cuda:0`` and ``cuda:1`` of one machine
give the same chunk, and under Ray each task takes the GPU Ray assigned it (Ray sets the task's
``CUDA_VISIBLE_DEVICES``, so its ``cuda`` is that GPU).

Example::

    >>> p = resolve("cpu", "auto")
    >>> p.device, p.precision, p.identity()
    ('cpu', 'fp32', {'device_type': 'cpu', 'precision': 'fp32'})
    >>> resolve("cpu", "fp16")
    Traceback (most recent call last):
    ...
    maskattn.errors.MaskAttnError: --precision fp32 or bf16 on the CPU (its autocast has no fast float16); got --precision fp16. Fix: pass --precision fp32 (or bf16), or --device cuda
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

from maskattn.errors import MaskAttnError

__all__ = ["DEVICES", "PRECISIONS", "Placement", "resolve", "forward", "to_host", "available"]

DEVICES = ("auto", "cpu", "cuda", "cuda:N")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
_NAMES = {v: k for k, v in _DTYPES.items()}


def available() -> str:
    """What this process can run on, in words (for error messages)."""
    if not torch.cuda.is_available():
        return "cpu only (torch.cuda.is_available() is False" + (
            f"; this torch is built for CUDA {torch.version.cuda})" if torch.version.cuda else "; a CPU-only torch build)")
    n = torch.cuda.device_count()
    return "cpu, " + ", ".join(f"cuda:{i} ({torch.cuda.get_device_name(i)})" for i in range(n))


def _parse_device(device: str) -> torch.device:
    text = str(device).strip().lower()
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit()):
        return torch.device(text)
    raise MaskAttnError("--device auto, cpu, cuda or cuda:N", got=repr(device), fix="pass one of those")


@dataclass(frozen=True)
class Placement:
    """A resolved device (``"cpu"``, ``"cuda"``, ``"cuda:1"``) and precision (``fp32``, ``bf16``, ``fp16``)."""

    device: str
    precision: str

    @property
    def type(self) -> str:
        return torch.device(self.device).type

    @property
    def dtype(self) -> torch.dtype:
        return _DTYPES[self.precision]

    def identity(self) -> dict:
        """What of the placement changes a chunk's values (recorded in its provenance; see the module's notes)."""
        return {"device_type": self.type, "precision": self.precision}

    def check_here(self) -> None:
        """Refuse, naming what there is, a CUDA placement this process cannot honour (run where the network runs)."""
        if self.type != "cuda":
            return
        if not torch.cuda.is_available():
            raise MaskAttnError(f"--device {self.device} on a machine with a CUDA GPU", got=available(),
                                fix="pass --device cpu (or auto), or run on a GPU machine")
        index = torch.device(self.device).index
        if index is not None and index >= torch.cuda.device_count():
            raise MaskAttnError(f"--device {self.device}", got=available(), fix="pass one of the devices listed")
        # on the placement's GPU, not the current one (is_bf16_supported asks about the current device)
        if self.precision == "bf16" and torch.cuda.get_device_capability(torch.device(self.device))[0] < 8:
            raise MaskAttnError(f"--precision bf16 on {self.device}", got=f"{available()}: no bfloat16 support",
                                fix="pass --precision fp16 (or fp32)")

    def prepare(self, model: torch.nn.Module) -> torch.nn.Module:
        """``model`` on this device (moved once: a model already there is left as it is), its weights checked.

        Weights stored in float32 run under any precision (autocast). Weights stored in bfloat16 / float16
        run only in that precision — autocast does not widen them, so ``fp32`` would silently be the
        checkpoint's own — and never on the CPU in float16."""
        self.check_here()
        dtypes = {p.dtype for p in model.parameters() if p.is_floating_point()}
        if len(dtypes) > 1:
            raise MaskAttnError("a model whose floating-point weights share one dtype",
                                got=", ".join(sorted(_NAMES.get(d, str(d)) for d in dtypes)),
                                fix="load the checkpoint into the float32 model (model.float()) and pick --precision")
        stored = next(iter(dtypes), torch.float32)
        if stored not in _NAMES:
            raise MaskAttnError("weights in float32, bfloat16 or float16", got=str(stored),
                                fix="convert the checkpoint to float32 (model.float())")
        if stored != torch.float32 and _NAMES[stored] != self.precision:
            raise MaskAttnError(f"--precision {self.precision} for weights stored in {_NAMES[stored]}",
                                got=f"a {_NAMES[stored]} checkpoint",
                                fix=f"pass --precision {_NAMES[stored]}, or load the weights into a float32 model "
                                    "(model.float()) for fp32")
        if stored == torch.float16 and self.type == "cpu":
            raise MaskAttnError("float16 weights on a CUDA device", got="--device cpu",
                                fix="pass --device cuda, or load the weights into a float32 model (model.float())")
        here = next(model.parameters(), None)
        if here is None or not self.holds(here.device):
            model = model.to(self.device)
        return model

    def holds(self, device: torch.device) -> bool:
        """Whether a tensor on ``device`` is on this placement's device: ``cuda`` is the current GPU, so a model
        on ``cuda:0`` is there already (``cuda:0 != cuda`` as ``torch.device``s, which moved it every chunk)."""
        want = torch.device(self.device)
        if device.type != want.type:
            return False
        if want.index is None:
            return want.type != "cuda" or device.index == torch.cuda.current_device()
        return device.index == want.index

    def inputs(self, x: torch.Tensor) -> torch.Tensor:
        """A chunk's input tensor on this device (one copy per chunk)."""
        return x.to(self.device)

    def autocast(self):
        """The forward's precision: autocast to bf16 / fp16, or nothing for fp32."""
        if self.precision == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(self.type, dtype=self.dtype)


def forward(placement: "Placement | None", model: torch.nn.Module, x, *, masks=None, heads=False, call=None,
            skip=(), images=None):
    """One chunk's forward where ``placement`` says: ``(call or model)(x)`` under ``torch.no_grad`` and its
    autocast, inside ``mask_dynamic(model, masks, heads=heads, skip=skip)`` when masks are given, outputs back
    on the CPU as float32 (``to_host``). ``x``: a tensor, or a list of dicts of tensors (MapAnything's views);
    masks stay on the CPU — ``mask_dynamic`` moves each key mask to the device once per block.
    ``placement=None``: the CPU in float32. ``images``: the frames the masks describe, passed to ``mask_dynamic``
    (moved with ``x``) for families run through their own loop, whose forward is not what ``call`` calls."""
    from maskattn import mask_dynamic

    placement = placement or Placement("cpu", "fp32")
    model = placement.prepare(model)
    x = _to(x, placement.device)
    named = {} if images is None else {"images": _to(images, placement.device)}
    with torch.no_grad(), placement.autocast():
        if masks is None:
            return to_host((call or model)(x))
        with mask_dynamic(model, torch.as_tensor(masks), heads=heads, skip=skip, **named):
            return to_host((call or model)(x))


def _to(value, device):
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if isinstance(value, dict):
        return {k: _to(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to(v, device) for v in value)
    return value


def resolve(device: str = "auto", precision: str = "auto", *, here: bool = True) -> Placement:
    """The ``Placement`` of ``--device`` / ``--precision``.

    ``here=False``: the network runs in other processes (Ray tasks on GPU nodes): the device is not
    checked against this machine — each task checks it where it runs (``Placement.check_here``) — and
    ``auto`` precision on CUDA is bf16 (that of every GPU since Ampere; a task on an older GPU refuses).
    """
    if precision not in PRECISIONS:
        raise MaskAttnError(f"--precision in {PRECISIONS}", got=repr(precision))
    if str(device).strip().lower() == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        dev = _parse_device(device)
    name = str(dev)
    if precision == "auto":
        if dev.type == "cpu":
            precision = "fp32"
        elif here and torch.cuda.is_available():
            precision = "bf16" if torch.cuda.get_device_capability(dev)[0] >= 8 else "fp16"
        else:
            precision = "bf16"
    if dev.type == "cpu" and precision == "fp16":
        raise MaskAttnError("--precision fp32 or bf16 on the CPU (its autocast has no fast float16)",
                            got="--precision fp16", fix="pass --precision fp32 (or bf16), or --device cuda")
    placement = Placement(name, precision)
    if here:
        placement.check_here()
    return placement


def to_host(value):
    """Tensors in ``value`` (a tensor, or dicts / lists / tuples of them) on the CPU, narrower floating ones
    (bf16, fp16) widened to float32; float64 stays float64 (a model that computes its poses in double keeps them).

    >>> to_host({"depth": torch.ones(2, dtype=torch.bfloat16), "ids": [torch.arange(2)]})
    {'depth': tensor([1., 1.]), 'ids': [tensor([0, 1])]}
    """
    if isinstance(value, torch.Tensor):
        value = value.detach()
        if value.is_floating_point():
            return value.to("cpu", torch.float64 if value.dtype == torch.float64 else torch.float32)
        return value.cpu()
    if isinstance(value, dict):
        return {k: to_host(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_host(v) for v in value)
    return value
