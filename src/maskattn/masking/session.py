"""``mask_dynamic``: a context manager that gives dynamic image-token keys −inf in every attention call.

Inside the block, each attention module of the model (found by its family's adapter) has its keys
masked: the module's own ``attn_mask`` keyword where it has one, else SDPA / softmax interception
for the duration of that module's forward. Queries are untouched (the paper masks keys/values only)
and special tokens (cls, registers, camera, scale) are never masked. Leaving the block — normally or
by an exception — removes every hook and mode; the model is exactly as before.

Example::

    >>> import torch
    >>> from maskattn import mask_dynamic
    >>> from maskattn.testing import TinyReconstructor
    >>> model, images = TinyReconstructor(), torch.rand(1, 2, 3, 28, 28)
    >>> masks = torch.zeros(1, 2, 28, 28, dtype=torch.bool); masks[:, :, :14, :14] = True
    >>> with mask_dynamic(model, masks) as session:
    ...     out = model(images)
    >>> [row["role"] for row in session.report()][:3]
    ['frame', 'frame', 'global']
"""

from __future__ import annotations

import fnmatch
import math
import threading
import warnings
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import torch

from maskattn.errors import LayoutError, MaskAttnError, UnmaskableAttentionError
from maskattn.masking import backends, fastpath
from maskattn.masking.adapters import Site, plan_for
from maskattn.masking.intercept import AttentionInterceptor
from maskattn.masking.layout import TokenLayout
from maskattn.tokens import as_bool_masks, pixel_to_token

__all__ = ["mask_dynamic", "MaskSession"]

FULL_FRAME_POLICIES = ("unmask", "raise")
_THREAD = threading.local()  # .sessions: the active sessions of this thread, innermost last


def _active_sessions() -> list:
    if not hasattr(_THREAD, "sessions"):
        _THREAD.sessions = []
    return _THREAD.sessions


@dataclass
class _KeyMaskEntry:
    layout: TokenLayout
    label: str
    keymask: torch.Tensor | None  # (rows, N) bool, True = masked; None if nothing is masked
    n_masked: int
    fraction: float
    full_rows: int
    views: dict = field(default_factory=dict)  # (ndim, kind, dtype) -> broadcast view (rows, 1…, 1, N)

    def view(self, ndim: int, kind: str = "keep", dtype=None) -> torch.Tensor:
        """The key mask shaped (rows, 1…, 1, N) for an ndim-dim call: ``keep`` (bool, True = attend),
        ``masked`` (bool, True = masked) or ``bias`` (0 / −inf in ``dtype``); made once, then reused."""
        k = (ndim, kind, dtype)
        v = self.views.get(k)
        if v is None:
            rows, n = self.keymask.shape
            m = self.keymask.view((rows,) + (1,) * (ndim - 2) + (n,))
            if kind == "keep":
                v = ~m
            elif kind == "masked":
                v = m
            else:
                v = torch.zeros(m.shape, dtype=dtype, device=m.device).masked_fill_(m, float("-inf"))
            self.views[k] = v
        return v


@dataclass
class _SiteStats:
    role: str
    door: str
    calls: int = 0
    keys: int = 0
    masked: int = 0
    layouts: set = field(default_factory=set)
    backends: set = field(default_factory=set)
    max_masked_weight: float | None = None
    unmasked_full_rows: int = 0


class MaskSession:
    """The state of one ``mask_dynamic`` block: token masks, hooks, per-module statistics.

    Use it through ``mask_dynamic``. After (or inside) the block, ``report()`` lists per attention
    module its role, the layout used, the number of calls and the fraction of keys masked;
    ``summary()`` prints that as a table; ``assert_covered()`` raises if a module was never reached.
    """

    def __init__(self, model: torch.nn.Module, masks, *, patch_size: int | None = None,
                 layout: TokenLayout | Mapping[str, TokenLayout] | None = None, backend: str = "auto",
                 skip: Iterable[str] = (), full_frame: str = "unmask", audit: bool = False):
        if not isinstance(model, torch.nn.Module):
            raise MaskAttnError("a torch.nn.Module", got=type(model).__name__)
        if backend not in backends.BACKENDS:
            raise MaskAttnError(f"backend in {backends.BACKENDS}", got=repr(backend))
        if full_frame not in FULL_FRAME_POLICIES:
            raise MaskAttnError(f"full_frame in {FULL_FRAME_POLICIES}", got=repr(full_frame))
        self.model, self.backend, self.full_frame, self.audit = model, backend, full_frame, audit
        self.plan = plan_for(model)
        self.skip = tuple(skip)
        self.sites = [s for s in self.plan.sites if not self._skipped(s.name)]
        if not self.plan.sites:
            raise MaskAttnError(
                "a model with attention modules", got=f"none found in {type(model).__name__} by the {self.plan.adapter} adapter",
                fix="describe the model with an adapter, or check that this is a transformer")
        self._apply_layout_override(layout)
        self.patch_size = self._resolve_patch_size(patch_size)
        pixels = as_bool_masks(masks)
        if pixels.ndim == 3:
            pixels = pixels.unsqueeze(0)
        if pixels.ndim != 4:
            raise MaskAttnError("masks of shape (S, H, W) or (B, S, H, W)", got=f"shape {tuple(pixels.shape)}",
                                fix="stack one mask per frame; add a leading batch axis for B > 1")
        grid = pixel_to_token(pixels, self.patch_size)  # (B, S, h, w)
        self.batch, self.frames, self.grid = grid.shape[0], grid.shape[1], tuple(grid.shape[2:])
        self.tokens = grid.reshape(self.batch, self.frames, -1)
        model_p = self.plan.patch_size or self.patch_size
        self.pixel_shape = (self.batch, self.frames, self.grid[0] * model_p, self.grid[1] * model_p)
        self.stats = {s.name: _SiteStats(s.role, s.door) for s in self.sites}
        self.warnings: list[str] = []
        self._cache: dict = {}
        self._inferred_prefix: int | None = None
        self._handles: list = []
        self._tls = threading.local()
        self._entered = False
        # per attention module: "mode" (TorchFunctionMode), "learn" (mode now, maybe fast later) or "fast"
        self._route = {id(s.module): ("learn" if s.door == "intercept" and fastpath.uses_functional_sdpa(s.module)
                                      else "mode") for s in self.sites}
        self._acquired = False

    # ---- set-up -------------------------------------------------------------------------------
    def _skipped(self, name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, pattern) for pattern in self.skip)

    def _apply_layout_override(self, layout):
        if layout is None:
            return
        if isinstance(layout, TokenLayout):
            for s in self.sites:
                s.layout = layout
            return
        if not isinstance(layout, Mapping):
            raise MaskAttnError("layout= a TokenLayout or a mapping {role or module-name pattern: TokenLayout}",
                                got=type(layout).__name__)
        for s in self.sites:
            for key, value in layout.items():
                if key == s.role or fnmatch.fnmatchcase(s.name, key):
                    s.layout = value

    def _resolve_patch_size(self, patch_size):
        if patch_size is None:
            patch_size = self.plan.patch_size
        if patch_size is None:
            raise MaskAttnError("patch_size= for this model", got="none found on its patch embedding",
                                fix="pass patch_size=P (or patch_size=1 for masks that are already token grids)")
        if not isinstance(patch_size, int) or patch_size < 1:
            raise MaskAttnError("patch_size as a positive int", got=repr(patch_size))
        return patch_size

    # ---- context ------------------------------------------------------------------------------
    def __enter__(self) -> "MaskSession":
        if self._entered:
            raise MaskAttnError("a fresh mask_dynamic(...) per with-block", got="a session entered twice")
        self._entered = True
        try:
            if "learn" in self._route.values():
                fastpath.acquire()
                self._acquired = True
            for site in self.sites:
                if site.door == "attn_mask":
                    self._handles.append(site.module.register_forward_pre_hook(
                        self._hook_pre_kwarg(site), with_kwargs=True))
                else:
                    self._handles.append(site.module.register_forward_pre_hook(self._hook_pre_intercept(site)))
                    self._handles.append(site.module.register_forward_hook(
                        self._hook_post_intercept(site), with_kwargs=True, always_call=True))
            embeds = self.plan.patch_embeds if (self.plan.adapter != "generic" or len(self.plan.patch_embeds) == 1) else []
            for name, module in embeds:
                self._handles.append(module.register_forward_hook(self._hook_grid(name)))
            for module, fn in self.plan.input_hooks:
                self._handles.append(module.register_forward_pre_hook(self._hook_inputs(fn), with_kwargs=True))
        except BaseException:
            self._close()
            raise
        _active_sessions().append(self)
        return self

    def __exit__(self, *exc) -> None:
        self._close()

    def _close(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()
        for _, mode in reversed(getattr(self._tls, "stack", [])):
            if isinstance(mode, AttentionInterceptor):
                mode.__exit__(None, None, None)
        self._tls.stack = []
        fastpath.clear(self)
        if self._acquired:
            fastpath.release()
            self._acquired = False
        sessions = _active_sessions()
        if self in sessions:
            sessions.remove(self)
        self._cache.clear()

    def _is_current(self) -> bool:
        for session in reversed(_active_sessions()):
            if session.model is self.model:
                return session is self
        return False

    # ---- hooks --------------------------------------------------------------------------------
    def _hook_pre_intercept(self, site: Site):
        def pre(module, args):
            if not self._is_current():
                return None
            if not hasattr(self._tls, "stack"):
                self._tls.stack = []
            if self._route[id(module)] == "fast":
                self._tls.stack.append((site, fastpath.push(self, site)))
                return None
            mode = AttentionInterceptor(self, site)
            mode.__enter__()
            self._tls.stack.append((site, mode))
            return None
        return pre

    def _hook_post_intercept(self, site: Site):
        def post(module, args, kwargs, output):
            stack = getattr(self._tls, "stack", [])
            if not stack or stack[-1][0] is not site:
                return None
            _, mode = stack.pop()
            if isinstance(mode, fastpath.Counter):
                fastpath.pop(self, site)
                if mode.seen == 0 and output is not None:
                    # the fast door saw no SDPA: redo this forward under the full mode, and keep the mode
                    self._route[id(module)] = "mode"
                    rerun = AttentionInterceptor(self, site)
                    with rerun:
                        output = module.forward(*args, **kwargs)
                    mode = rerun
                    if mode.seen:
                        return output
            else:
                mode.__exit__(None, None, None)
                if self._route[id(module)] == "learn" and mode.seen and not mode.seen_softmax:
                    self._route[id(module)] = "fast"
            if mode.seen == 0 and output is not None:
                raise UnmaskableAttentionError(
                    f"{site.name} ({type(module).__name__}): an attention module that calls "
                    "scaled_dot_product_attention or a softmax over its keys",
                    got="a forward in which maskattn saw neither, so its keys could not be masked",
                    fix=f"pass skip=['{site.name}'] if it is not attention, or add an adapter for this model")
            return None
        return post

    def _hook_pre_kwarg(self, site: Site):
        def pre(module, args, kwargs):
            if not self._is_current():
                return None
            x = next((a for a in list(args) + list(kwargs.values()) if isinstance(a, torch.Tensor)), None)
            if x is None or x.ndim != 3:
                raise LayoutError(f"{site.name}: hidden states (rows, tokens, channels) as its first input",
                                  got="no such tensor" if x is None else f"shape {tuple(x.shape)}")
            entry = self._entry(site, x.shape[0], x.shape[1], x.device)
            if entry.keymask is None:
                return None
            bias = entry.view(4, "bias", x.dtype)
            given = kwargs.get(site.mask_arg)
            if given is not None:  # always additive here: timm's manual path adds the mask to its logits
                if not given.is_floating_point():
                    given = torch.zeros_like(given, dtype=x.dtype).masked_fill(~given, float("-inf"))
                bias = backends.combine(entry.view(4, "keep"), given, False, None, None)
            self.stats[site.name].backends.add("bias(attn_mask)")
            return args, {**kwargs, site.mask_arg: bias}
        return pre

    def _hook_grid(self, name: str):
        def post(module, args, output):
            if not self._is_current() or not isinstance(output, torch.Tensor) or output.ndim != 4:
                return None
            rows, h, w = output.shape[0], output.shape[2], output.shape[3]
            if (h, w) != self.grid or rows != self.batch * self.frames:
                raise LayoutError(
                    f"{name}: the patch embedding to produce {self.batch * self.frames} frames (B={self.batch} × "
                    f"S={self.frames}) of {self.grid[0]}×{self.grid[1]} tokens, as the masks say",
                    got=f"{rows} frames of {h}×{w} tokens",
                    fix="give one mask per input frame, at the resolution the model receives "
                        "(after its resize/crop/pad; see maskattn.tokens.replay)")
            return None
        return post

    def _hook_inputs(self, fn):
        def pre(module, args, kwargs):
            if self._is_current():
                fn(args, kwargs, self)
            return None
        return pre

    # ---- key masks ----------------------------------------------------------------------------
    def _layout_for(self, site: Site, rows: int, n_keys: int) -> TokenLayout:
        if site.layout is not None:
            return site.layout
        B, S, hw = self.tokens.shape
        if rows == B * S and n_keys >= hw:
            k = n_keys - hw
            self._inferred_prefix = k
            return TokenLayout(prefix=k)
        extra = n_keys - S * hw
        if rows == B and extra >= 0:
            k = self._inferred_prefix
            if k is not None and extra - S * k >= 0:
                return TokenLayout(prefix=k, global_end=extra - S * k)
            if extra % S == 0:
                return TokenLayout(prefix=extra // S)
            candidates = [TokenLayout(prefix=p, global_end=extra - S * p) for p in range(extra // S + 1)]
            raise LayoutError(
                f"{site.name}: a global call whose extra tokens can be placed unambiguously",
                got=f"{rows} rows × {n_keys} keys = {S} frames × {hw} patches + {extra} others; candidates: "
                    + ", ".join(map(str, candidates[:6])),
                fix="pass layout=TokenLayout(...) naming where the special tokens sit")
        raise LayoutError(
            f"{site.name}: frame attention ({B * S} rows) or global attention ({B} rows) over at least "
            f"{hw} patch tokens per frame", got=f"{rows} rows × {n_keys} keys",
            fix="check the masks' frame count and resolution, or pass layout=TokenLayout(...)")

    def _entry(self, site: Site, rows: int, n_keys: int, device) -> "_KeyMaskEntry":
        """The prepared key mask of one call shape, built once per (layout, shape, device) and reused by every layer."""
        key = (site.layout, rows, n_keys, device)
        entry = self._cache.get(key)
        if entry is None:
            layout = self._layout_for(site, rows, n_keys)
            keymask = layout.key_mask(self.tokens, rows, n_keys, where=site.name)
            dead = keymask.all(dim=1)
            full_rows = int(dead.sum())
            if full_rows:
                keymask = self._full_rows(site, keymask, dead)
            entry = _KeyMaskEntry(layout, f"{layout.kind_of(self.tokens, rows, n_keys)} {layout}",
                                  keymask.to(device) if bool(keymask.any()) else None, int(keymask.sum()),
                                  float(keymask.float().mean()), full_rows)
            if site.layout is not None:
                self._cache[key] = entry
        stats = self.stats[site.name]
        stats.calls += 1
        stats.keys += rows * n_keys
        stats.masked += entry.n_masked
        stats.unmasked_full_rows += entry.full_rows
        stats.layouts.add(entry.label)
        return entry

    def _full_rows(self, site: Site, keymask: torch.Tensor, dead: torch.Tensor) -> torch.Tensor:
        msg = (f"{site.name}: {int(dead.sum())} attention row(s) would have every key masked (a frame whose "
               "patches are all dynamic, in a layer without special tokens)")
        if self.full_frame == "raise":
            raise MaskAttnError(msg.replace("would have", "to have at least one static key, but"),
                                fix='pass full_frame="unmask" to leave such rows unmasked in that layer')
        if msg not in self.warnings:
            self.warnings.append(msg)
            warnings.warn(msg + "; their keys are left unmasked there (full_frame='unmask')", stacklevel=4)
        keymask = keymask.clone()
        keymask[dead] = False
        return keymask

    # ---- the masked calls ---------------------------------------------------------------------
    def _sdpa(self, site: Site, func, call: dict):
        q, k, v = call.pop("query"), call.pop("key"), call.pop("value")
        entry = self._entry(site, k.shape[0], k.shape[-2], k.device)
        if entry.keymask is None:
            return func(q, k, v, **call)
        keymask = entry.keymask
        attn_mask, is_causal = call.pop("attn_mask", None), bool(call.pop("is_causal", False))
        model_mask = attn_mask is not None or is_causal
        chosen = backends.choose(self.backend, k.shape[-2], entry.fraction, model_mask)
        self.stats[site.name].backends.add(chosen)
        keep = entry.view(k.ndim, "keep")
        if chosen == "compact":
            if self.audit:
                self._audit_sdpa(site, q, k, v, keep, keymask, call)
            return backends.compact_sdpa(func, q, k, v, keymask, **call)
        mask = backends.combine(keep, attn_mask, is_causal, q, k) if model_mask else keep
        if mask.is_floating_point() and mask.dtype != q.dtype:
            mask = mask.to(q.dtype)
        if self.audit:
            self._audit_sdpa(site, q, k, v, mask, keymask, call)
        return func(q, k, v, attn_mask=mask, is_causal=False, **call)

    def _audit_sdpa(self, site, q, k, v, mask, keymask, call):
        if call.get("enable_gqa") and q.shape[-3] != k.shape[-3]:
            k = k.repeat_interleave(q.shape[-3] // k.shape[-3], dim=-3)
        scale = call.get("scale") or 1.0 / math.sqrt(q.shape[-1])
        logits = (q.float() @ k.float().transpose(-2, -1)) * scale
        logits = logits.masked_fill(~mask, float("-inf")) if mask.dtype == torch.bool else logits + mask.float()
        view = keymask.view((k.shape[0],) + (1,) * (k.ndim - 3) + (1, k.shape[-2]))
        self._audit_weights(site, logits.softmax(-1), view)

    def _audit_weights(self, site, weights: torch.Tensor, masked_view: torch.Tensor):
        if not self.audit:
            return
        on_masked = weights.detach().masked_select(masked_view.expand_as(weights))
        if on_masked.numel():
            top = float(on_masked.abs().max())
            stats = self.stats[site.name]
            stats.max_masked_weight = top if stats.max_masked_weight is None else max(stats.max_masked_weight, top)

    # ---- reporting ----------------------------------------------------------------------------
    def report(self) -> list[dict]:
        """Per attention module: name, role, door, calls, layouts, masked_fraction, backends, max_masked_weight."""
        rows = []
        for site in self.sites:
            s = self.stats[site.name]
            rows.append({"name": site.name, "role": s.role, "door": s.door, "calls": s.calls,
                         "layouts": sorted(s.layouts), "backends": sorted(s.backends),
                         "masked_fraction": (s.masked / s.keys) if s.keys else 0.0,
                         "max_masked_weight": s.max_masked_weight, "unmasked_full_rows": s.unmasked_full_rows})
        for pattern in self.skip:
            for site in self.plan.sites:
                if fnmatch.fnmatchcase(site.name, pattern):
                    rows.append({"name": site.name, "role": site.role, "door": "skipped by user", "calls": 0,
                                 "layouts": [], "backends": [], "masked_fraction": 0.0,
                                 "max_masked_weight": None, "unmasked_full_rows": 0})
        return rows

    def max_masked_weight(self) -> float | None:
        """The largest attention weight seen on a masked key (needs ``audit=True``; None if none audited)."""
        seen = [s.max_masked_weight for s in self.stats.values() if s.max_masked_weight is not None]
        return max(seen) if seen else None

    def assert_covered(self) -> None:
        """Raise ``MaskAttnError`` if an attention module (not skipped) was never called in the block."""
        missing = [site.name for site in self.sites if self.stats[site.name].calls == 0]
        if missing:
            raise MaskAttnError("every attention module of the model to be called and masked",
                                got=f"no masked call of {missing}",
                                fix="run the model inside the block; pass skip=[...] for modules you mean to leave")

    def summary(self) -> str:
        """A readable table of ``report()``."""
        lines = [f"{'module':34} {'role':8} {'calls':>5} {'masked':>7}  layout"]
        for r in self.report():
            lay = "; ".join(r["layouts"]) or "-"
            lines.append(f"{r['name'][:34]:34} {r['role']:8} {r['calls']:5d} {100 * r['masked_fraction']:6.1f}%  {lay}")
        return "\n".join(lines)


def mask_dynamic(model: torch.nn.Module, masks, *, patch_size: int | None = None,
                 layout: TokenLayout | Mapping[str, TokenLayout] | None = None, backend: str = "auto",
                 skip: Iterable[str] = (), full_frame: str = "unmask", audit: bool = False) -> MaskSession:
    """Mask dynamic image tokens out of every attention call of ``model`` inside a ``with`` block.

    ``masks`` — bool (or 0/1, 0/255) tensor/array (S, H, W) or (B, S, H, W), True = dynamic, at the
    resolution of the images the model receives; a token is dynamic if any pixel of its patch is.
    ``patch_size`` — taken from the model's patch embedding when found; ``1`` means the masks are token
    grids already. ``layout`` — a ``TokenLayout`` (or {role / module-name pattern: TokenLayout}) for a
    model the adapters do not know. ``backend`` — ``"bias"``, ``"compact"`` or ``"auto"``. ``skip`` —
    module-name patterns to leave unmasked on purpose. ``full_frame`` — what to do where a row would
    have every key masked: ``"unmask"`` (leave that row's keys unmasked in that layer, warn) or ``"raise"``.
    ``audit`` — recompute attention weights to record the largest weight on a masked key (slow; for proofs).

    Example::

        >>> import torch
        >>> from maskattn.testing import TinyReconstructor
        >>> model = TinyReconstructor()
        >>> masks = torch.zeros(1, 2, 28, 28, dtype=torch.bool); masks[0, 0, :14] = True
        >>> with mask_dynamic(model, masks, audit=True) as session:
        ...     _ = model(torch.rand(1, 2, 3, 28, 28))
        >>> session.max_masked_weight()
        0.0
    """
    return MaskSession(model, masks, patch_size=patch_size, layout=layout, backend=backend, skip=skip,
                       full_frame=full_frame, audit=audit)
