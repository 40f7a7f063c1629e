"""``mask_dynamic``: a context manager that gives dynamic image-token keys −inf in every attention call.

Inside the block, every attention module of the model — those its family's adapter names, and any
other module seen computing attention (``scaled_dot_product_attention`` or a softmax over keys) —
has its keys masked: through the module's own mask keyword where it has one (timm ``attn_mask``,
Hugging Face ``attention_mask``, ``nn.MultiheadAttention``'s ``key_padding_mask``), else by
interception of the call itself (``watch``). Queries are untouched (the paper masks keys/values
only) and special tokens (cls, registers, camera, scale) are never masked. Nothing is guessed
silently: the patch size and grid come from the module that consumes the images, the order of the
views is checked against the model's inputs, and a layout is taken from the adapter, from ``layout=``,
or established by following the patch tokens (``provenance``) — otherwise the call is refused.
Leaving the block — normally or by an exception — removes every hook and mode.

Why one file: the block's life — install the hooks, check the inputs, mask each call, remove every hook on
exit — is one state machine over one ``Session``; its parts with a concept of their own already live
apart (``images`` for the order check, ``provenance`` for layouts, ``heads`` for the prediction heads).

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
import weakref
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import torch

from maskattn.errors import LayoutError, MaskAttnError, UnmaskableAttentionError
from maskattn.masking import backends, doors, hooks, images, origins, provenance, report, sdpa_door, state, watch
from maskattn.masking import images as images_mod
from maskattn.masking import heads as heads_door
from maskattn.masking.adapters import Site, plan_for
from maskattn.masking.establish import PASS
from maskattn.masking.keymask import FULL_FRAME_POLICIES, KeyMask, build
from maskattn.masking.layout import TokenLayout
from maskattn.tokens import as_bool_masks, pixel_to_token

__all__ = ["mask_dynamic", "MaskSession"]



@dataclass
class _SiteStats:
    role: str
    door: str
    found: str = "adapter"
    calls: int = 0
    passed: int = 0
    keys: int = 0
    masked: int = 0
    layouts: set = field(default_factory=set)
    backends: set = field(default_factory=set)
    max_masked_weight: float | None = None
    unmasked_full_rows: int = 0


@dataclass
class _Call:
    """One running forward of an attention module: its tensor inputs and what was seen inside."""

    site: Site
    inputs: list  # only where the layout must be established on the call (else empty)
    seen: int = 0
    through: int = 0  # of those, calls made through the attribute F.scaled_dot_product_attention (sdpa_door)
    entry: object = None
    sent: tuple | None = None  # (mask, its boolean twin or None, model mask given) that a keyword door handed the module


@dataclass
class _Recording:
    """What an established forward saw, in order: every attention call's key ids ((rows, N) int32, or None: no
    patch key) and every patch embedding call's rows ((b, s) each). Masks are not in it: a later block with the
    same model and input geometry reads its own masks at the recorded ids (``replay``)."""

    calls: list = field(default_factory=list)  # [(site name, rows, n_keys, ids or None)]
    seeds: list = field(default_factory=list)  # [[(b, s), ...] per patch embedding call]
    # site name -> per visit of its module, in order: the number of attention calls it made, all through the
    # attribute F.scaled_dot_product_attention (replayed without the mode: sdpa_door), or None (replayed watched)
    visits: dict = field(default_factory=dict)
    adopted: set = field(default_factory=set)  # sites found by behaviour on the recorded forward: always watched
    names: frozenset = frozenset()  # the site names of ``calls``: set once, when the recording is saved
    # id(ids) -> (ids, the int64 gather index of ``MaskSession._dynamic_at``): made once per recorded ids tensor,
    # which the entry holds (its id cannot be reused while it is here), for every block that replays it
    gathers: dict = field(default_factory=dict)


class _Replay:
    def __init__(self, recording: _Recording):
        self.recording, self.call, self.seed = recording, 0, 0
        self.visits: dict = {}

    def next_visit(self, site: Site):
        """The number of calls the recorded visit of ``site`` at this place made through the attribute
        F.scaled_dot_product_attention, or None: this visit is watched (``sdpa_door``)."""
        n = self.visits.get(site.name, 0)
        self.visits[site.name] = n + 1
        plans = self.recording.visits.get(site.name)
        if site.name in self.recording.adopted or plans is None or n >= len(plans):
            return None
        return plans[n]

    def next_call(self, site: Site, rows: int, n_keys: int):
        calls = self.recording.calls
        if self.call >= len(calls) or calls[self.call][:3] != (site.name, rows, n_keys):
            expected = calls[self.call][:3] if self.call < len(calls) else "no further attention call"
            raise _diverged(f"attention call {self.call + 1}: {expected}", f"{site.name}, {rows} rows × {n_keys} keys")
        self.call += 1
        return calls[self.call - 1][3]

    def next_seed(self, pairs) -> None:
        seeds = self.recording.seeds
        if self.seed >= len(seeds) or seeds[self.seed] != pairs:
            raise _diverged(f"patch embedding call {self.seed + 1} on the frames it read then",
                            "other frames, or in another order")
        self.seed += 1

    def finish(self) -> None:
        if self.call != len(self.recording.calls) or self.seed != len(self.recording.seeds):
            raise _diverged(f"{len(self.recording.calls)} attention calls", f"{self.call}")


def _diverged(expected, got) -> LayoutError:
    return LayoutError(f"a forward that repeats the established one for this input geometry ({expected})",
                       got=got + ": the model took another path on inputs of the same shapes",
                       fix="pass replay=False to follow every forward's tokens")


# model -> {input geometry: _Recording}: established once per geometry, replayed by every later block
_RECORDINGS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_RECORDINGS_PER_MODEL = 16
_RECORDINGS_LOCK = threading.Lock()


def _geometry(args, kwargs) -> tuple:
    """The structure of a forward's inputs: every tensor's shape, dtype, device and strides, and the plain values."""
    parts: list = [("tuple", 2)]
    _walk(args, 1, parts)
    _walk(kwargs, 1, parts)
    return tuple(parts)


def _walk(x, depth: int, parts: list) -> None:
    if isinstance(x, torch.Tensor):
        parts.append(("T", x.shape, x.dtype, x.device, x.stride()))  # torch.Size: a tuple, equal and hashed as one
    elif isinstance(x, (list, tuple)) and depth < 6:
        parts.append((type(x).__name__, len(x)))
        for y in x:
            _walk(y, depth + 1, parts)
    elif isinstance(x, dict) and depth < 6:
        parts.append(("dict", tuple(map(str, x))))
        for y in x.values():
            _walk(y, depth + 1, parts)
    elif x is None or isinstance(x, (bool, int, float, str)):
        parts.append(("V", x))
    else:
        parts.append(("O", type(x).__qualname__))


class MaskSession:
    """The state of one ``mask_dynamic`` block: token masks, hooks, per-module statistics.

    Use it through ``mask_dynamic``. After (or inside) the block, ``report()`` lists per attention
    module its role, how it was found, the mask door, the layouts used, the number of calls and the
    fraction of keys masked; ``summary()`` prints that as a table; ``assert_covered()`` raises if a
    module was never reached.

    >>> import torch
    >>> from maskattn import mask_dynamic
    >>> from maskattn.testing import TinyReconstructor
    >>> model = TinyReconstructor(seed=0)
    >>> masks = torch.zeros(1, 2, 28, 28, dtype=torch.bool); masks[0, 0, :14] = True
    >>> with mask_dynamic(model, masks) as session:      # a MaskSession
    ...     _ = model(torch.rand(1, 2, 3, 28, 28))
    >>> session.assert_covered()                         # every attention module was called and masked
    >>> [(row["name"], row["role"], row["calls"]) for row in session.report()][:3]
    [('frame_blocks.0.attn', 'frame', 1), ('frame_blocks.1.attn', 'frame', 1), ('global_blocks.0.attn', 'global', 1)]
    >>> print(session.summary())                         # doctest: +ELLIPSIS
    module               role    found     door             calls  masked  layout
    frame_blocks.0.attn  frame   adapter   intercept            1   11.1%  frame TokenLayout(prefix=5)
    ...
    """

    def __init__(self, model: torch.nn.Module, masks, *, patch_size: int | None = None,
                 layout: TokenLayout | Mapping[str, TokenLayout] | None = None, backend: str = "auto",
                 skip: Iterable[str] = (), full_frame: str = "unmask", audit: bool = False,
                 heads: bool | Iterable[str] = False, replay: bool = True, images=None,
                 attention: Iterable[str] = ()):
        if not isinstance(model, torch.nn.Module):
            raise MaskAttnError("a torch.nn.Module", got=type(model).__name__)
        named = list(model.named_modules())  # one walk of the model for every question below that needs one
        _refuse_compiled(model, named)
        if backend not in backends.BACKENDS:
            raise MaskAttnError(f"backend in {backends.BACKENDS}", got=repr(backend))
        if full_frame not in FULL_FRAME_POLICIES:
            raise MaskAttnError(f"full_frame in {FULL_FRAME_POLICIES}", got=repr(full_frame))
        if patch_size is not None and (isinstance(patch_size, bool) or not isinstance(patch_size, int) or patch_size < 1):
            raise MaskAttnError("patch_size as a positive int", got=repr(patch_size))
        self.model, self.backend, self.full_frame, self.audit = model, backend, full_frame, audit
        if not isinstance(replay, bool):
            raise MaskAttnError("replay= True or False", got=repr(replay))
        self.replay = replay
        self.plan = plan_for(model)
        self._add_named_attention(attention)
        self.skip = tuple(skip)
        convs = images_mod.image_convs(model, named)
        if not self.plan.sites and (self.plan.adapter != "generic" or not convs):
            raise MaskAttnError(
                "a model with attention modules", got=f"none found in {type(model).__name__} by the {self.plan.adapter} adapter",
                fix="describe the model with an adapter, or check that this is a transformer")
        self.sites = [s for s in self.plan.sites if not self._skipped(s.name)]
        self._apply_layout_override(layout)
        pixels = as_bool_masks(masks)
        if pixels.ndim == 3:
            pixels = pixels.unsqueeze(0)
        if pixels.ndim != 4:
            raise MaskAttnError("masks of shape (S, H, W) or (B, S, H, W)", got=f"shape {tuple(pixels.shape)}",
                                fix="stack one mask per frame; add a leading batch axis for B > 1")
        self.pixels = pixels
        self.batch, self.frames = pixels.shape[:2]
        self.pixel_hw = tuple(pixels.shape[2:])
        self._given_frames = None
        if images is not None:
            self.give_frames(images)
        self._convs = {id(m): (n, m) for n, m in convs}
        self._require_consumer = any(m.in_channels == 3 for _, m in self._convs.values())
        self.patch_size = patch_size if patch_size is not None else self.plan.patch_size
        self.patch_source = "patch_size=" if patch_size is not None else (f"{self.plan.adapter} adapter" if self.plan.patch_size else None)
        if self.patch_size is None and not self._convs:
            raise MaskAttnError("patch_size= for this model", got="no patch embedding (a Conv2d with kernel == stride) in it",
                                fix="pass patch_size=P (or patch_size=1 for masks that are already token grids)")
        self.tokens = self.grid = None
        if self.patch_size is not None:
            self._set_grid(self.patch_size)
        self.stats = {s.name: _SiteStats(s.role, s.door, found=s.found) for s in self.sites}
        self._scopes: list = []
        self._view_order = None  # (B, S) input view at each position, while the model runs its views reordered
        self.warnings: list[str] = []
        self._by_module = {id(s.module): s for s in self.sites}
        self._skipped_ids = {id(s.module) for s in self.plan.sites if self._skipped(s.name)}
        self._names = {id(m): n for n, m in named}
        self._cache: dict = {}
        self.last_entry: dict = {}  # site name -> the KeyMask of its latest call (None: nothing masked)
        self._tls = threading.local()
        self._attached: list = []
        self._entered = False
        self.heads = self._resolve_heads(heads)
        self.stats_heads: dict = {}
        self._tracks = bool(self.heads)  # heads=True places the patch tokens of the heads' inputs (``provenance``)
        # Every call of a site without a declared layout is decided from its keys' own origins (``origins``).
        self._origins = self.plan.adapter == "generic" or any(s.layout is None for s in self.sites)
        self.view_order = "not checked"
        self.replayed = 0  # forwards whose key ids came from an established forward of the same geometry
        self._config = (tuple(skip), repr(layout), patch_size, self.pixel_shape, tuple(attention))

    # ---- set-up -------------------------------------------------------------------------------
    def _add_named_attention(self, patterns) -> None:
        """``attention=``: module-name patterns of attention modules the adapter did not find (peft's
        ``target_modules``), masked like any site; a pattern that names no module is refused."""
        if isinstance(patterns, str) or not all(isinstance(p, str) for p in patterns):
            raise MaskAttnError("attention= a list of module-name patterns", got=repr(patterns))
        known = {id(s.module) for s in self.plan.sites}
        for pattern in patterns:
            named = [(n, m) for n, m in self.model.named_modules() if n and fnmatch.fnmatchcase(n, pattern)]
            if not named:
                raise MaskAttnError(f"attention=[{pattern!r}] to match modules of {type(self.model).__name__}",
                                    got="no module", fix="use names as model.named_modules() gives them")
            for n, m in named:
                if id(m) not in known:
                    door = "key_padding_mask" if isinstance(m, torch.nn.MultiheadAttention) else "intercept"
                    self.plan.sites.append(Site(n, m, "auto", door, found="named"))
                    known.add(id(m))

    def give_frames(self, images) -> None:
        """The frames the masks describe, for the block's patch-embedding calls from now on (what ``images=`` names
        when the block opens): one block over several runs of a loop that is not the model's forward, each run on
        its own frames (``verify(..., images=...)`` of a streaming family hands each run's frames here)."""
        found = images_mod.find_images(images, *self.pixel_hw)
        frames = images_mod.frames_of(found, self.batch, self.frames)
        if frames is None:
            raise MaskAttnError(f"images= the {self.batch * self.frames} frames the masks describe, at "
                                f"{self.pixel_hw[0]}×{self.pixel_hw[1]}: (B, S, 3, H, W), (S, 3, H, W) or S tensors "
                                "(B, 3, H, W)", got=", ".join(str(tuple(t.shape)) for t in found) or "no such tensor")
        self._given_frames = frames

    def _skipped(self, name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, pattern) for pattern in self.skip)

    def _apply_layout_override(self, layout):
        if layout is None:
            return
        if isinstance(layout, TokenLayout):
            for s in self.sites:
                if s.role != PASS:
                    s.layout = layout
            return
        if not isinstance(layout, Mapping):
            raise MaskAttnError("layout= a TokenLayout or a mapping {role or module-name pattern: TokenLayout}",
                                got=type(layout).__name__)
        for s in self.sites:
            for key, value in layout.items():
                if key == s.role or fnmatch.fnmatchcase(s.name, key):
                    s.layout = value

    def _resolve_heads(self, heads) -> dict:
        """{id(module): name} of the prediction heads whose patch-token inputs are neutralised (``heads=``)."""
        if heads is False or heads is None:
            return {}
        if heads is True:
            named = dict(self.plan.heads)
            if not named:
                raise MaskAttnError("heads=True for a model whose adapter names its prediction heads",
                                    got=f"the {self.plan.adapter} adapter names none for {type(self.model).__name__}",
                                    fix="pass heads=['depth_head', 'pose_head*', ...] (module-name patterns)")
            return {id(m): n for n, m in named.items()}
        if isinstance(heads, str) or not all(isinstance(p, str) for p in heads):
            raise MaskAttnError("heads= True, False or a list of module-name patterns", got=repr(heads))
        patterns = list(heads)
        found = {id(m): n for n, m in self.model.named_modules() if n and any(fnmatch.fnmatchcase(n, p) for p in patterns)}
        if not found:
            raise MaskAttnError(f"heads={patterns} to match modules of {type(self.model).__name__}", got="no module",
                                fix="use names as model.named_modules() gives them")
        return found

    def _set_grid(self, P: int) -> None:
        grid = pixel_to_token(self.pixels, P)  # (B, S, h, w); checks H % P, W % P
        self.patch_size, self.grid = P, tuple(grid.shape[2:])
        self.tokens = grid.reshape(self.batch, self.frames, -1)
        if hasattr(self, "_cache"):  # (set up after the first grid, where patch_size= is given)
            self._cache.pop("dynamic, padded", None)  # read from the new tokens

    @property
    def pixel_shape(self) -> tuple[int, int, int, int]:
        """(B, S, H, W) of the masks."""
        return (self.batch, self.frames) + self.pixel_hw

    def contains(self, module) -> bool:
        """Whether ``module`` is a module of this block's model (the machinery's: the per-thread stack asks)."""
        return id(module) in self._names

    # ---- context ------------------------------------------------------------------------------
    def __enter__(self) -> "MaskSession":
        if self._entered:
            raise MaskAttnError("a fresh mask_dynamic(...) per with-block", got="a session entered twice")
        self._entered = True
        try:
            modules = {id(self.model): self.model}
            modules.update({id(s.module): s.module for s in self.sites})
            modules.update({i: m for i, (_, m) in self._convs.items()})
            modules.update({id(m): m for m, _ in self.plan.input_hooks})
            modules.update({id(m): m for m in self.plan.entries})
            modules.update({i: m for m in self.model.modules() if (i := id(m)) in self.heads})
            for module in modules.values():
                hooks.attach(module)
                self._attached.append(module)
            state.sessions().append(self)
            watch.enter()
            self._watching = True
            for scope in self.plan.scopes:
                entered = scope(self)
                entered.__enter__()
                self._scopes.append(entered)
        except BaseException:
            self._close()
            raise
        if self._tracks:
            provenance.start(self.batch, self.frames)
        if self._origins:
            origins.start()
        return self

    def __exit__(self, *exc) -> None:
        self._close()

    def _close(self) -> None:
        while self._scopes:
            self._scopes.pop().__exit__(None, None, None)
        self._restore_view_order()
        sessions = state.sessions()
        if self in sessions:
            sessions.remove(self)
        state.running()[:] = [r for r in state.running() if r[0] is not self]
        sdpa_door.drop(self)
        if getattr(self._tls, "suspended", False):  # a replayed forward cut short: the mode back on its stack first
            self._tls.suspended = False
            watch.resume()
        if getattr(self, "_watching", False):
            self._watching = False
            watch.exit()
        for module in self._attached:
            hooks.detach(module)
        self._attached.clear()
        self._cache.clear()
        self._tls.replaced = {}

    # ---- called by the hooks ------------------------------------------------------------------
    def before(self, module, args, kwargs):
        """The forward-pre-hook of the model and of every attention module (the machinery's: maskattn's shared hooks
        call it)."""
        if module is self.model:  # a new forward: the images it was given, to check the order tokenized
            self._restore_view_order()
            if self._tracks:
                provenance.start(self.batch, self.frames)  # this block's B and S (a nested block may have set others)
            H, W = self.pixel_hw
            following = self._begin_forward(args, kwargs) if self._origins else False
            with torch._C.DisableTorchFunction():
                found = images.find_images((args, kwargs), H, W)
                self._tls.frames = images.frames_of(found, self.batch, self.frames)
            for t in found if following else ():  # pixels reach the keys only through the patch embedding
                origins.put(t, origins.lost("the input images, read by an op other than the patch embedding"))
            self._tls.replaced = {}  # heads=True: this forward's rewritten head inputs, shared by the heads reading them
        for m, fn in self.plan.input_hooks:
            if m is module:
                fn(args, kwargs, self)
        head = self.heads.get(id(module))
        if head is not None:
            self._check_tokenized_for(head)
            return heads_door.neutralise(self, head, args, kwargs)
        site = self._by_module.get(id(module))
        if site is None:
            return None
        record = _Call(site, [])
        visit = self._visit(module, site, record)
        if visit is not None and visit.kind is sdpa_door.FREE:
            pass  # a replayed visit whose calls all come through F.scaled_dot_product_attention: the door masks them
        elif getattr(self._tls, "suspended", False):  # a replayed forward enters an attention module: watch inside it
            self._tls.inside = getattr(self._tls, "inside", 0) + 1
            if self._tls.inside == 1:
                watch.resume()
        state.running().append((self, site, record))
        if site.door in doors.KWARG_DOORS:
            return doors.open_door(self, site, args, kwargs, record)
        return None

    def _visit(self, module, site: Site, record: _Call):
        """Open this visit of ``site``'s module on the door (``sdpa_door``): learned on a recorded forward, replayed
        without the mode where the recording found every call of it through the attribute, else watched."""
        replay, recording = getattr(self._tls, "replay", None), getattr(self._tls, "recording", None)
        if recording is not None:
            plans = recording.visits.setdefault(site.name, [])
            plans.append(None)
            # learned only where it can be replayed, and with no torch-function mode but the watcher (another one
            # may compare the functions it sees with the attribute: it is left as it is)
            learn = site.door == "intercept" and self.replay and torch._C._len_torch_function_stack() == 1
            kind = sdpa_door.LEARN if learn else sdpa_door.PASS
            return sdpa_door.push(sdpa_door.Visit(self, module, site, record, kind, index=len(plans) - 1))
        if replay is None:
            return None
        expected = replay.next_visit(site)
        free = (expected is not None and site.door == "intercept" and getattr(self._tls, "suspended", False)
                and getattr(self._tls, "inside", 0) == 0 and sdpa_door.free_now() and len(state.sessions()) == 1
                and not provenance.active() and torch._C._len_torch_function_stack() == 0)
        kind = sdpa_door.FREE if free else sdpa_door.PASS
        return sdpa_door.push(sdpa_door.Visit(self, module, site, record, kind, expected))

    def _begin_forward(self, args, kwargs) -> bool:
        """Replay the recording of this input geometry, or follow the tokens' origins and record them (True)."""
        self._tls.replay = self._tls.recording = None
        with torch._C.DisableTorchFunction():  # reading the inputs' shapes is no op of the model's
            key = (_geometry(args, kwargs), self._config, self.model.training)
        self._tls.geometry = key
        with _RECORDINGS_LOCK:
            recording = _RECORDINGS.get(self.model, {}).get(key) if self.replay and not self.heads else None
        missing = recording.names.difference(self.stats) if recording is not None else ()
        if missing:  # sites found by behaviour on the recorded forward: watched from the start this time
            by_name = {n or "<model>": m for n, m in self.model.named_modules()}
            for name in missing:
                if name in by_name and id(by_name[name]) not in self._skipped_ids:
                    self._new_site(name, by_name[name])
            missing = recording.names.difference(self.stats)
        if recording is not None and not missing:
            origins.stop()  # nothing to follow: the ids come from the recording
            self._tls.replay = _Replay(recording)
            self._tls.suspended = watch.suspend()  # and no op outside an attention module is seen
            self._tls.inside = 0
            return False
        origins.start()
        origins.new_forward()
        for t in images.tensors_in((args, kwargs)):  # values computed from the inputs: an index from them is data
            origins.taint(t)
        self._tls.recording = _Recording()
        return True

    def _end_forward(self, output) -> None:
        replay, recording = getattr(self._tls, "replay", None), getattr(self._tls, "recording", None)
        self._tls.replay = self._tls.recording = None
        if replay is not None:
            if getattr(self._tls, "suspended", False):
                self._tls.suspended = False
                watch.resume()
            origins.start()
            replay.finish()
            self.replayed += 1
        elif recording is not None and output is not None and self.replay and not self.heads \
                and origins.data_dependent() is None and recording.calls \
                and not origins.kept_after_forward(list(images.tensors_in(output))):
            with _RECORDINGS_LOCK:
                saved = _RECORDINGS.setdefault(self.model, {})
                if len(saved) >= _RECORDINGS_PER_MODEL:
                    saved.pop(next(iter(saved)))
                recording.names = frozenset(c[0] for c in recording.calls)  # no call is added to it after this
                saved[self._tls.geometry] = recording

    def after(self, module, args, kwargs, output) -> None:
        """The forward hook of the model and of every attention module (the machinery's: maskattn's shared hooks call
        it); raises ``UnmaskableAttentionError`` for a module that ran no attention it could mask."""
        if module is self.model:
            self._tls.replaced = {}  # the forward is over: its head inputs are not held past it
            if self._origins:
                self._end_forward(output)
            if output is not None and not self.plan.sites and not any(st.calls for st in self.stats.values()):
                raise MaskAttnError(
                    "a model with attention modules", got=f"none found in {type(self.model).__name__}: no module is "
                    "nn.MultiheadAttention, calls scaled_dot_product_attention or is named attention, and its forward "
                    "ran no softmax over patch-token keys", fix="describe the model with an adapter, or check that "
                    "this is a transformer")
        conv = self._convs.get(id(module))
        if conv is not None and output is not None and args:
            self._observe_conv(conv[0], module, args[0], output)
        site = self._by_module.get(id(module))
        if site is None:
            return
        visit = sdpa_door.pop(self, module)
        free = visit is not None and visit.kind is sdpa_door.FREE
        if getattr(self._tls, "suspended", False) and not free:
            self._tls.inside = getattr(self._tls, "inside", 1) - 1
            if self._tls.inside == 0:
                watch.suspend()
        running = state.running()
        record = running.pop()[2] if running and running[-1][1] is site else None
        if free and output is not None and visit.record.seen != visit.expected:  # no call of it may go unseen
            seen = visit.record.seen
            raise _diverged(f"{site.name}: {visit.expected} attention call(s) through "
                            "torch.nn.functional.scaled_dot_product_attention, as on the recorded forward",
                            f"{seen}" + (" (the others took a way a replay does not see without the mode: a name "
                                         "bound at import, torch._C._nn, a softmax)" if seen < visit.expected else ""))
        if record is None:
            return
        if visit is not None and visit.kind is sdpa_door.LEARN:
            recording = getattr(self._tls, "recording", None)
            plans = recording.visits.get(site.name) if recording is not None else None
            if plans is not None and visit.index < len(plans) and visit.installed and not visit.nested \
                    and record.seen and record.through == record.seen:
                plans[visit.index] = record.seen
        if site.door == "intercept" and record.seen == 0 and output is not None:
            raise UnmaskableAttentionError(
                f"{site.name} ({type(module).__name__}): an attention module that calls "
                "scaled_dot_product_attention or a softmax over its keys",
                got="a forward in which maskattn saw neither, so its keys could not be masked",
                fix=f"pass skip=['{site.name}'] if it is not attention, or add an adapter for this model")

    def adopt(self, module, frame, softmax=None):
        """A module computing attention where no adapter pointed: mask it from now on (found by behaviour)."""
        if id(module) in self._skipped_ids:
            return None
        site = self._by_module.get(id(module))
        if softmax is not None and not self._looks_like_attention(softmax):
            return None
        if site is None:
            name = self._names.get(id(module), type(module).__name__) or "<model>"
            if not self._origins:
                raise UnmaskableAttentionError(
                    f"{name} ({type(module).__name__}): attention where the {self.plan.adapter} adapter names none",
                    got="a softmax or scaled_dot_product_attention call in a module no site covers, in a block that does "
                        "not follow the tokens' origins (every site of this adapter declares its layout)",
                    fix=f"add the module to the {self.plan.adapter} adapter (maskattn.masking.adapters), or pass "
                        f"skip=['{name}'] if it is not attention over image tokens")
            site = self._new_site(name, module)
            recording = getattr(self._tls, "recording", None)
            if recording is not None:  # its first visit ran before its hooks: its visits are always watched
                recording.adopted.add(name)
        return self, site, _Call(site, [])

    def _new_site(self, name: str, module) -> Site:
        """A site found by behaviour (now, or on the forward a replayed record was made on)."""
        site = Site(name, module, "auto", "intercept", None)
        self.sites.append(site)
        self._by_module[id(module)] = site
        self.stats[name] = _SiteStats("auto", "intercept", found="behaviour")
        hooks.attach(module)
        self._attached.append(module)
        return site

    def _looks_like_attention(self, softmax) -> bool:
        args, kwargs = softmax
        x = args[0] if args else kwargs.get("input")
        dim = args[1] if len(args) > 1 else kwargs.get("dim")
        if not isinstance(x, torch.Tensor) or dim is None or not x.ndim:
            return False
        if self._origins:
            ids, origin = origins.key_ids(x, dim)
            return ids is not None or origin is not None  # a softmax over patch-token keys (or keys it cannot place)
        if x.ndim < 3 or dim % x.ndim != x.ndim - 1 or self.tokens is None:
            return False
        hw = self.tokens.shape[-1]  # no origins followed in this block: a softmax shaped like attention is refused
        return (x.shape[0] == self.batch * self.frames and x.shape[-1] >= hw) or (
            x.shape[0] == self.batch and x.shape[-1] >= self.frames * hw)

    def _observe_conv(self, name, conv, x, out) -> None:
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or not isinstance(out, torch.Tensor):
            return
        consumer = getattr(self._tls, "consumer", None)
        if tuple(x.shape[-2:]) != self.pixel_hw:
            if x.shape[1] == 3:
                self._tls.seen_sizes = getattr(self._tls, "seen_sizes", set()) | {f"{name}: {x.shape[-2]}×{x.shape[-1]}"}
                if consumer in (None, id(conv)):
                    self._tls.consumer = None  # the images now reach the patch embedding at another size
            return
        if consumer not in (None, id(conv)):
            return  # another module tokenizes the images; this one embeds something else at that size
        ph, pw = conv.kernel_size
        if ph != pw:
            raise LayoutError(f"{name}: square patches", got=f"{ph}×{pw} patches", fix="pass layout= and token-grid masks (patch_size=1)")
        if self.patch_size is None:
            self._set_grid(ph)
            self.patch_source = f"observed on {name}"
        elif self.patch_size != ph and self.patch_size != 1:
            raise LayoutError(f"{name}: the images tokenized with {self.patch_size}×{self.patch_size} patches ({self.patch_source})",
                              got=f"{name} consumes {x.shape[-2]}×{x.shape[-1]} images with {ph}×{ph} patches",
                              fix=f"pass patch_size={ph} or leave it out")
        B, S = self.batch, self.frames
        rows, h, w = out.shape[0], out.shape[2], out.shape[3]
        frames = getattr(self._tls, "frames", None) or self._given_frames
        if self._origins and (h, w) == self.grid and (rows != B * S or frames is not None):
            self._seed_origins(name, x, out, frames)
            self._tls.consumer = id(conv)
            return
        if (h, w) != self.grid or rows != B * S:
            raise LayoutError(
                f"{name}: the patch embedding to produce {B * S} frames (B={B} × S={S}) of {self.grid[0]}×{self.grid[1]} "
                "tokens, as the masks say",
                got=f"{rows} frames of {h}×{w} tokens",
                fix="give one mask per input frame, at the resolution the model receives "
                    "(after its resize/crop/pad; see maskattn.tokens.replay)")
        self._tls.consumer = id(conv)
        if self._tracks:
            provenance.seed(out, h, w, self.plan.image_order)
        if self._origins:  # the rows' frames could not be checked against the model's inputs: the plan's order
            order = images._rows(B, S, self.plan.image_order)
            origins.seed(out, self._ids_of_rows(order))
            self._tls.seeded = True
            if getattr(self._tls, "replay", None) is not None:
                self._tls.replay.next_seed(order)
            elif getattr(self._tls, "recording", None) is not None:
                self._tls.recording.seeds.append(order)
        if frames is not None:
            self._tls.frames = None  # checked once per forward
            images.check_order(x, frames, self.plan.image_order, name)
            self.view_order = "checked against the model's inputs"

    def _ids_of_rows(self, pairs) -> torch.Tensor:
        """(rows, 1, h, w) token ids of patch embedding rows holding input frames ``pairs`` [(b, s), …]."""
        h, w = self.grid
        base = torch.tensor([(b * self.frames + s) * h * w for b, s in pairs], dtype=torch.int32)
        return (base.view(-1, 1, 1, 1) + torch.arange(h * w, dtype=torch.int32).view(1, 1, h, w))

    def _seed_origins(self, name, x, out, frames) -> None:
        """Seed the origins of a patch embedding's output: each row's frame proven against the model's inputs
        (in the plan's order, the other batch order, or — rows of some views only, any order — by content)."""
        B, S = self.batch, self.frames
        rows = out.shape[0]
        if frames is None:
            raise LayoutError(
                f"{name}: the patch embedding's {rows} rows to be matched to the masks' frames",
                got=f"{rows} rows where the masks have B·S = {B * S} frames, and the model's inputs hold no images "
                    f"of {self.pixel_hw[0]}×{self.pixel_hw[1]} to match them against",
                fix="pass images= (the frames the masks describe) to mask_dynamic, for a model fed one frame per "
                    "call or entered through another method than forward")
        with torch._C.DisableTorchFunction():  # maskattn's own comparison: no op of it is the model's
            pairs = images.match_rows(x, frames, self.plan.image_order, name, self.tokens_in_input_order())
        replay, recording = getattr(self._tls, "replay", None), getattr(self._tls, "recording", None)
        self._tls.seeded = True
        if replay is not None:
            replay.next_seed(pairs)  # the rows are the recorded ones; no origin is followed in a replayed forward
            return
        if recording is not None:
            recording.seeds.append(pairs)
        origins.seed(out, self._ids_of_rows(pairs))
        if self._tracks:  # heads=True places its inputs' patch tokens by spans, which know the two batch orders only
            order = next((o for o in ("bs", "sb") if pairs == images._rows(B, S, o)), None)
            if order is not None:
                provenance.seed(out, *out.shape[2:], order)
        self.view_order = "checked against the model's inputs"

    def follow_view_order(self, order: torch.Tensor, where: str) -> None:
        """The model now runs its views in ``order`` ((B, S): the input view at each position): mask in that order."""
        if self.tokens is None:
            return
        if self._view_order is None:
            self._tokens_in_input_order = self.tokens
        self._view_order = order
        self.tokens = self._tokens_in_input_order[torch.arange(self.batch)[:, None], order]
        self._cache.clear()
        self.view_order = f"followed the model's reordering ({where})"

    def tokens_in_input_order(self) -> torch.Tensor:
        """The token masks (B, S, h·w) in the order the model was given its views (``tokens`` follows its reordering)."""
        return self._tokens_in_input_order if self._view_order is not None else self.tokens

    def tokens_on(self, device, input_order: bool = False) -> torch.Tensor:
        """The token masks (``tokens``, or ``tokens_in_input_order()``) on ``device``: copied once per block and order."""
        key = ("tokens", str(device), input_order)
        moved = self._cache.get(key)
        if moved is None:
            moved = self._cache[key] = (self.tokens_in_input_order() if input_order else self.tokens).to(device)
        return moved

    def _restore_view_order(self) -> None:
        if self._view_order is not None:
            self.tokens, self._view_order = self._tokens_in_input_order, None
            self._cache.clear()

    # ---- key masks ----------------------------------------------------------------------------
    def _check_tokenized_for(self, name: str) -> None:
        self._check_tokenized(Site(name, self.model, "pass"))

    def _check_tokenized(self, site: Site) -> None:
        if self.tokens is None or (self._require_consumer and getattr(self._tls, "consumer", None) is None
                                   and self.patch_size != 1):
            H, W = self.pixel_hw
            seen = sorted(getattr(self._tls, "seen_sizes", set()))
            raise LayoutError(
                f"{site.name}: the model's patch embedding to receive images at the masks' resolution {H}×{W} "
                "before its attention runs",
                got=("images of other sizes: " + "; ".join(seen)) if seen else "no patch embedding consumed such images",
                fix="give masks at the resolution the model tokenizes (after its own resize / crop / pad: see "
                    "maskattn.tokens.replay and the family's *_masks helper), one per input frame, as (S, H, W) — "
                    "check H and W are not swapped")

    def entry(self, site: Site, rows: int, n_keys: int, device, record: _Call | None, keys=None) -> KeyMask | None:
        """The key mask of one call (None: the call has no patch keys and passes through unchanged).

        ``keys``: (tensor, key axis, row axis, feature axes) of the call's keys, for a site without a declared
        layout: the mask is read from the keys' origins (``origins``), never from the call's shape."""
        if site.layout is None and site.role != PASS:
            return self._entry_from_origins(site, rows, n_keys, device, keys)
        self._check_tokenized(site)
        layout = site.layout
        if layout == PASS or site.role == PASS:
            return self._passed(site, f"passed through: {rows} rows × {n_keys} keys, no patch keys")
        key = (layout, rows, n_keys, device)
        entry = self._cache.get(key)
        if entry is None:
            km = layout.key_mask(self.tokens, rows, n_keys, where=site.name)
            kind = layout.kind_of(self.tokens, rows, n_keys)
            entry = build(f"{kind} {layout}", km, device, where=site.name, policy=self.full_frame, seen_warnings=self.warnings)
            self._cache[key] = entry
        return self._counted(site, entry, rows * n_keys, entry.label)

    def _passed(self, site: Site, label: str) -> None:
        stats = self.stats[site.name]
        self.last_entry[site.name] = None
        stats.calls += 1
        stats.passed += 1
        stats.layouts.add(label)
        return None

    def _counted(self, site: Site, entry: KeyMask, n_row_keys: int, label: str) -> KeyMask:
        stats = self.stats[site.name]
        self.last_entry[site.name] = entry
        stats.calls += 1
        stats.keys += n_row_keys
        stats.masked += entry.n_masked
        stats.unmasked_full_rows += entry.full_rows
        stats.layouts.add(label)
        return entry

    def _entry_from_origins(self, site: Site, rows: int, n_keys: int, device, keys) -> KeyMask | None:
        if keys is None or not self._origins:
            raise LayoutError(f"{site.name}: the keys of this attention call, to read their origins",
                              got="a call whose keys maskattn cannot see", fix="pass layout=TokenLayout(...) for it")
        replay = getattr(self._tls, "replay", None)
        if replay is not None:
            ids = replay.next_call(site, rows, n_keys)
        else:
            ids = self._established_ids(site, rows, n_keys, keys)
        if ids is None:
            return self._passed(site, f"passed through: {rows} rows × {n_keys} keys, no patch keys (proven: none "
                                      "derives from an image patch)")
        # A replayed call hands back the recording's own ids tensor: known by identity (held in the entry, so its
        # id cannot be reused while cached); a followed one by its values.
        with torch._C.DisableTorchFunction():
            key = ("recorded", id(ids), device) if replay is not None else (
                "origins", rows, n_keys, ids.numpy().tobytes(), str(device))
            cached = self._cache.get(key)
            entry = cached[1] if cached is not None and (replay is None or cached[0] is ids) else None
            if entry is None:
                km = self._dynamic_at(ids, replay.recording if replay is not None else None)
                entry = build("", km, device, where=site.name, policy=self.full_frame, seen_warnings=self.warnings)
                dynamic = entry.n_masked + entry.full_rows * n_keys  # a full row: all its keys were dynamic
                entry.label = f"followed: the keys' own origins, {dynamic} of {rows * n_keys} row keys dynamic"
                self._cache[key] = (ids, entry)
        return self._counted(site, entry, rows * n_keys, "followed: every key's own origin")

    def _dynamic_at(self, ids: torch.Tensor, recording: "_Recording | None" = None) -> torch.Tensor:
        """Bool, ids' shape: True where the id is a dynamic patch token of the block's masks (NONE: False).

        Two halves, each made once: the block's token masks in input order with one False after them (in
        ``_cache``, cleared whenever the masks' order changes), and the ids' gather index (a negative id — no patch
        token — reads that False), kept in ``recording`` for ids read back from it (they do not change)."""
        dyn = self._cache.get("dynamic, padded")
        if dyn is None:
            flat = self.tokens_in_input_order().reshape(-1)
            dyn = self._cache["dynamic, padded"] = torch.cat([flat, flat.new_zeros(1)])
        held = recording.gathers.get(id(ids)) if recording is not None else None
        if held is not None and held[0] is ids:
            index = held[1]
        else:
            index = torch.where(ids >= 0, ids.long(), -1)  # -1: the False after the tokens
            if recording is not None:
                recording.gathers[id(ids)] = (ids, index)
        return dyn[index]  # one gather, no boolean indexing (no sync)

    def _established_ids(self, site: Site, rows: int, n_keys: int, keys) -> torch.Tensor | None:
        self._check_tokenized(site)
        if not getattr(self._tls, "seeded", False):
            H, W = self.pixel_hw
            raise LayoutError(
                f"{site.name}: the images' patch tokens to be followed from the patch embedding to this call",
                got=f"no Conv2d patch embedding (kernel == stride) consumed images of {H}×{W} in this block before it",
                fix="give masks at the resolution the model tokenizes, or pass layout=TokenLayout(...) (and "
                    "patch_size=) for a model whose patch embedding is not a Conv2d")
        ids = self._origin_ids(site, rows, n_keys, keys)
        recording = getattr(self._tls, "recording", None)
        if recording is not None:
            recording.calls.append((site.name, rows, n_keys, ids))
        return ids

    def _origin_keymask(self, site: Site, rows: int, n_keys: int, keys) -> torch.Tensor | None:
        """(rows, n_keys) bool, True = a dynamic patch key, read from the keys' origins; None: no key is a patch token."""
        ids = self._origin_ids(site, rows, n_keys, keys)
        return None if ids is None else self._dynamic_at(ids)

    def _origin_ids(self, site: Site, rows: int, n_keys: int, keys) -> torch.Tensor | None:
        """(rows, n_keys) int32 token ids of a call's keys (NONE: no patch token), or None: no key is a patch token."""
        t, key_dim, row_dim, feature_dims = keys
        ids, origin = origins.key_ids(t, key_dim, feature_dims)
        if ids is None and origin is None:
            return None
        if ids is None:
            raise LayoutError(
                f"{site.name}: keys whose image-patch tokens can be placed (followed from the patch embedding)",
                got=f"{rows} rows × {n_keys} keys computed by {origin.why or 'an op maskattn does not follow'}"
                    + (" — their tokens' places are unknown" if origin.lost else
                       ", which mixes several patch tokens into one key, so no key mask can keep the dynamic ones out"),
                fix=("open one block over the whole stream — with mask_dynamic(model, masks, images=frames): … — so "
                     "the cache keeps the origins of the frames it came from" if origin.why == origins.EARLIER else
                     f"pass layout={{'{site.name}': TokenLayout(...)}} if you know where its patch keys sit, "
                     f"skip=['{site.name}'] to leave it unmasked on purpose, or report the model" if origin.lost else
                     # a mix: no layout can place a key made of several tokens, so none is suggested
                     "keep the dynamic tokens out of that op before this call (for a prediction head's input: "
                     f"heads=True), or skip=['{site.name}'] to leave this call unmasked on purpose (its outputs then "
                     "see the dynamic pixels)"))
        ids = ids.movedim((row_dim % t.ndim, key_dim % t.ndim), (0, -1))
        rest = tuple(range(1, ids.ndim - 1))
        if any(ids.shape[d] > 1 for d in rest):
            if not all(bool((ids == ids.narrow(d, 0, 1)).all()) for d in rest):
                raise LayoutError(f"{site.name}: one key mask per row of this call", got="keys whose tokens differ "
                                  "across heads or queries of one row", fix="report the model")
        ids = ids[(slice(None),) + (0,) * len(rest) + (slice(None),)]  # (rows or 1, N)
        ids = ids.expand(rows, n_keys) if ids.shape != (rows, n_keys) else ids
        dyn = self.tokens_in_input_order().reshape(-1)
        if int(ids.max()) >= dyn.numel():
            raise LayoutError(f"{site.name}: keys from the block's {dyn.numel()} patch tokens",
                              got=f"a token id {int(ids.max())}", fix="one block per forward of the masks' frames")
        return ids.contiguous()

    # ---- the masked calls ---------------------------------------------------------------------
    def sdpa(self, site: Site, func, call: dict, record: _Call):
        """One ``scaled_dot_product_attention`` call of ``site``, run with its key mask (the machinery's: maskattn's
        mode routes the call here)."""
        q, k, v = call.pop("query"), call.pop("key"), call.pop("value")
        if site.door in doors.KWARG_DOORS:  # the mask came in by keyword already
            return self._sdpa_behind_door(site, func, q, k, v, call, record)
        entry = self.entry(site, k.shape[0], k.shape[-2], k.device, record, keys=(k, -2, 0, (-1,)))
        if entry is None or entry.keymask is None:
            return func(q, k, v, **call)
        keymask = entry.keymask
        attn_mask, is_causal = call.pop("attn_mask", None), bool(call.pop("is_causal", False))
        if attn_mask is not None and attn_mask.is_floating_point() and attn_mask.dtype != q.dtype:
            attn_mask = attn_mask.to(q.dtype)  # judge rows left without a key in the dtype the kernel adds (autocast)
        model_mask = attn_mask is not None or is_causal
        chosen = entry.chosen(self.backend, k.shape[-2], model_mask, k.device.type)
        if chosen == "flex":
            reason = backends.flex_refusal(q, k, v, call, model_mask)
            if reason is not None and self.backend == "auto":
                chosen = "bias"  # the table's flex where flex cannot take the call: the bias path is exact too
            elif reason is not None:
                raise self._flex_refused(site, reason)
        if chosen == "flex":
            return self._flex(site, q, k, v, entry, call)
        self.stats[site.name].backends.add(chosen)
        keep = entry.view(k.ndim, "keep")
        if chosen == "compact":
            if self.audit:
                self._audit_sdpa(site, q, k, keep, keymask, call)
            return backends.compact_with(entry.compact(), func, q, k, v, **call)
        mask = backends.combine(keep, attn_mask, is_causal, q, k) if model_mask else keep
        if self.audit:
            self._audit_sdpa(site, q, k, mask, keymask, call)
        return func(q, k, v, attn_mask=mask, is_causal=False, **call)

    def _sdpa_behind_door(self, site, func, q, k, v, call, record):
        """SDPA inside a module whose keyword door carried the mask: the door's additive mask, where it reaches
        SDPA as it was handed (or a view of it), is swapped for its boolean twin (``backends.bool_twin``),
        or — with ``backend="flex"`` — replaced by flex attention over the key mask."""
        entry, mask = record.entry, call.get("attn_mask")
        if self._origins and site.layout is None and origins.active():
            self._prove_door(site, entry, self._origin_keymask(site, k.shape[0], k.shape[-2], (k, -2, 0, (-1,))))
        if entry is None or entry.keymask is None:
            return func(q, k, v, **call)
        twin = backends.bool_twin(record.sent[0], record.sent[1], mask) if record.sent and mask is not None else None
        if self.backend == "flex":
            sent, _, given = record.sent or (None, None, True)
            whole = twin is not None and mask.shape == sent.shape and mask.stride() == sent.stride()
            rest = {n: a for n, a in call.items() if n != "attn_mask"}
            reason = ("an attention mask that is not maskattn's key mask as the door handed it to the module"
                      if not whole or given else backends.flex_refusal(q, k, v, rest, bool(rest.get("is_causal"))))
            if reason is not None:
                raise self._flex_refused(site, reason)
            rest.pop("is_causal", None)
            return self._flex(site, q, k, v, entry, rest)
        if twin is not None:
            call = {**call, "attn_mask": twin}
        if self.audit and call.get("attn_mask") is not None:
            self._audit_sdpa(site, q, k, call["attn_mask"], entry.keymask, call)
        return func(q, k, v, **call)

    def _flex(self, site, q, k, v, entry, call):
        self.stats[site.name].backends.add("flex")
        if self.audit:
            self._audit_sdpa(site, q, k, entry.view(k.ndim, "keep"), entry.keymask, call)
        return backends.flex_sdpa(q, k, v, entry.block_mask(q.shape[-2]), scale=call.get("scale"),
                                  enable_gqa=call.get("enable_gqa", False), where=site.name)

    def _flex_refused(self, site, reason) -> MaskAttnError:
        return MaskAttnError(f"{site.name}: an attention call that flex_attention can take (backend='flex')",
                             got=reason, fix='pass backend="auto" (or "bias"), which masks this call exactly')

    def softmax(self, site: Site, func, args, kwargs, record: _Call):
        """One softmax over attention logits of ``site``, run with its key mask (the machinery's: maskattn's mode
        routes the call here)."""
        x = args[0] if args else kwargs["input"]
        dim = args[1] if len(args) > 1 else kwargs.get("dim")
        if not isinstance(x, torch.Tensor) or x.ndim < 3 or dim is None or dim % x.ndim != x.ndim - 1:
            if site.door in doors.KWARG_DOORS:
                return func(*args, **kwargs)
            raise UnmaskableAttentionError(
                f"{site.name}: a softmax over the last (key) axis of attention logits (rows, …, queries, keys)",
                got=f"softmax over dim={dim} of shape {tuple(getattr(x, 'shape', ()))}",
                fix=f"pass skip=['{site.name}'] if this module is not attention, or report the model")
        if site.door in doors.KWARG_DOORS:
            entry = record.entry
            if self._origins and site.layout is None and site.door == "attn_mask" and origins.active():
                self._prove_door(site, entry, self._origin_keymask(site, x.shape[0], x.shape[-1], (x, -1, 0, ())))
            if entry is not None and entry.keymask is not None and self.backend == "flex":
                raise self._flex_refused(site, "attention written as a softmax over q·kᵀ (no SDPA call to run as flex)")
            weights = func(*args, **kwargs)
            if entry is not None and entry.keymask is not None:
                self._audit_weights(site, weights, entry.keymask)
            return weights
        entry = self.entry(site, x.shape[0], x.shape[-1], x.device, record, keys=(x, -1, 0, ()))
        if entry is None or entry.keymask is None:
            return func(*args, **kwargs)
        if self.backend == "flex":
            raise self._flex_refused(site, "attention written as a softmax over q·kᵀ (no SDPA call to run as flex)")
        view = entry.view(x.ndim, "masked")
        rest = args[1:] if args else ()
        kwargs = {k: v for k, v in kwargs.items() if k != "input"}
        weights = func(x.masked_fill(view, float("-inf")), *rest, **kwargs)
        self._audit_weights(site, weights, entry.keymask)
        return weights

    def _prove_door(self, site: Site, entry, km) -> None:
        """The mask a keyword door handed the module (read from its hidden states) must be the one its keys' own
        origins give: a module whose keys are not its hidden states (cross-attention) is refused, not mis-masked."""
        if km is not None:
            km = km.clone()
            km[km.all(dim=1)] = False  # the full-row policy, as ``keymask.build`` applies it
        sent = entry.keymask.cpu() if entry is not None and entry.keymask is not None else None
        if (km is None or not bool(km.any())) and sent is None:
            return
        if km is None or sent is None or sent.shape != km.shape or not torch.equal(sent, km):
            raise LayoutError(
                f"{site.name}: the keys of its attention call to be the hidden states its mask keyword "
                f"({site.mask_arg}) was computed from", got="keys from other tokens (cross-attention or a memory)",
                fix=f"pass skip=['{site.name}'] to leave it unmasked on purpose, or report the model so that its "
                    "adapter masks it by interception")

    def last_masked(self, site: Site) -> bool:
        """Whether the latest call of ``site`` was masked or proven to hold no patch key (its weights are clean)."""
        return site.name in self.last_entry

    def _audit_sdpa(self, site, q, k, mask, keymask, call):
        if call.get("enable_gqa") and q.shape[-3] != k.shape[-3]:
            k = k.repeat_interleave(q.shape[-3] // k.shape[-3], dim=-3)
        scale = call.get("scale") or 1.0 / math.sqrt(q.shape[-1])
        logits = (q.float() @ k.float().transpose(-2, -1)) * scale
        logits = logits.masked_fill(~mask, float("-inf")) if mask.dtype == torch.bool else logits + mask.float()
        self._audit_weights(site, logits.softmax(-1), keymask)

    def _audit_weights(self, site, weights: torch.Tensor, keymask: torch.Tensor):
        if not self.audit:
            return
        rows, n = keymask.shape
        w = weights.detach()
        if w.shape[0] != rows and w.shape[0] % rows == 0:  # (rows·heads, L, N), as nn.MultiheadAttention computes it
            w = w.reshape(rows, w.shape[0] // rows, *w.shape[1:])
        view = keymask.view((rows,) + (1,) * (w.ndim - 2) + (n,))
        on_masked = w.masked_select(view.expand_as(w))
        if on_masked.numel():
            top = float(on_masked.abs().max())
            stats = self.stats[site.name]
            stats.max_masked_weight = top if stats.max_masked_weight is None else max(stats.max_masked_weight, top)

    # ---- reporting (maskattn.masking.report) --------------------------------------------------
    def report(self) -> list[dict]:
        """Per attention module: name, role, found (adapter / code / name / type / behaviour), door, calls,
        passed, layouts, masked_fraction, backends, max_masked_weight, unmasked_full_rows."""
        return report.rows(self)

    def max_masked_weight(self) -> float | None:
        """The largest attention weight seen on a masked key (needs ``audit=True``; None if none audited)."""
        return report.max_masked_weight(self)

    def assert_covered(self) -> None:
        """Raise ``MaskAttnError`` if an attention module (not skipped) was never called in the block."""
        report.assert_covered(self)

    def summary(self) -> str:
        """A readable table of ``report()``: full module names; skipped and never-called modules say so."""
        return report.summary(self)


def _refuse_compiled(model, named=None) -> None:
    modules = (m for _, m in named) if named is not None else model.modules()
    compiled = type(model).__name__ == "OptimizedModule" or any(
        getattr(m, "_compiled_call_impl", None) is not None for m in modules)
    if compiled:
        raise MaskAttnError(
            "an eager (uncompiled) model: masking runs in Python around each attention call",
            got="a torch.compile'd model" + (" (torch.compile wrapper)" if type(model).__name__ == "OptimizedModule" else " (module.compile())"),
            fix="pass the eager module (for a wrapper: compiled._orig_mod) inside the block, and compile outside it")


def mask_dynamic(model: torch.nn.Module, masks, *, patch_size: int | None = None,
                 layout: TokenLayout | Mapping[str, TokenLayout] | None = None, backend: str = "auto",
                 skip: Iterable[str] = (), full_frame: str = "unmask", audit: bool = False,
                 heads: bool | Iterable[str] = False, replay: bool = True, images=None,
                 attention: Iterable[str] = ()) -> MaskSession:
    """Mask dynamic image tokens out of every attention call of ``model`` inside a ``with`` block.

    ``masks`` — bool (or 0/1, 0/255) tensor/array (S, H, W) or (B, S, H, W), True = dynamic, at the
    resolution of the images the model tokenizes; a token is dynamic if any pixel of its patch is.
    ``patch_size`` — read from the module that consumes the images when left out; ``1`` means the masks
    are token grids already. ``layout`` — a ``TokenLayout`` (or {role / module-name pattern: TokenLayout})
    for a model whose special tokens cannot be followed. ``backend`` — ``"bias"``, ``"compact"``, ``"flex"``
    (``flex_attention``; a call it cannot take is refused, see ``maskattn.masking.backends``) or ``"auto"``
    (per call, from the device's calibration table). ``skip`` — module-name patterns to leave unmasked on purpose. ``full_frame`` — what to do
    where a row would have every key masked: ``"unmask"`` (leave that row's keys unmasked in that
    layer, warn) or ``"raise"``. ``audit`` — recompute attention weights to record the largest weight on
    a masked key (slow; for proofs; see also ``maskattn.verify``). ``heads`` — ``True`` (the heads the
    adapter names) or module-name patterns: before those modules run, dynamic patch tokens in their inputs
    are replaced by their frame's static mean, so pooled and convolutional outputs at static pixels see
    static content only (``maskattn.masking.heads``); ``False`` is the paper's method. ``replay`` — the first
    forward of a model on inputs of one geometry (shapes, dtypes, strides) follows its tokens op by op and records
    every attention call's key ids; later forwards and blocks on that geometry read the ids back instead of
    following (each call's rows and keys checked against the record, refused if they differ). A forward whose
    arrangement depends on its values (indices or branches computed from patch tokens, state from an earlier
    forward) is never recorded; ``replay=False`` follows every forward. ``images`` — the frames the masks describe,
    for a model fed one frame per call or entered through another method than ``forward`` (``model.inference``, a
    streaming loop): each patch embedding call's rows are matched against them on the pixels. One block may span a
    whole stream: keys read back from a KV cache or a memory keep the masks of the frames they came from; a cache
    carried from an earlier block is refused (its origins are gone). ``attention`` — module-name patterns of
    attention modules to mask that the adapter does not find (as peft's ``target_modules``; attention is also
    found by behaviour); a whole family is described once with ``maskattn.masking.adapters.register``.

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
                       full_frame=full_frame, audit=audit, heads=heads, replay=replay, images=images,
                       attention=attention)
