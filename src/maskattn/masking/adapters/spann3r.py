"""Adapter for Spann3R (github.com/HengyiWang/spann3r): the generic path, its prediction heads, and its memory's two
decisions taken outside attention.

Its ``forward(frames)`` runs the whole stream in one call; every attention call — the DUSt3R encoder and decoders,
the value encoder, the memory read (``SpatialMemory.memory_read``: a hand-written softmax over ``einsum`` q·kᵀ,
whose keys are the frames written so far) — is decided from its keys' own origins, so a frame's dynamic keys get
zero weight from every later frame.

Under a block, for this model:

- **heads=True is required.** A frame's memory value is computed from the ``pts3d`` its DPT head predicts (a
  second patch embedding of it, then the value encoder), and the DPT head convolves across patch tokens: under the
  plain block the static tokens' values carry dynamic content into every later frame. With ``heads=True`` every
  input of ``dust3r.downstream_head1`` / ``downstream_head2`` has its dynamic patch tokens neutralised
  (``maskattn.masking.heads``), so each head's outputs are computed from static content only; their origins are
  cleared (they hold no dynamic content), and the value encoder's attention over them passes through. The plain
  block is refused before the forward, naming ``heads=True``.
- ``SpatialMemory.check_sim`` (a frame is not written when the mean cosine similarity of its key tokens to one
  working-memory frame's exceeds ``sim_thresh``) takes that mean over the patches static in both frames, so
  whether a frame is written never depends on dynamic pixels; identical to upstream's where no pixel is dynamic.
- ``SpatialMemory.memory_prune`` (past ``long_mem_size`` long-term tokens: the ``topk`` of the attention each
  memory token received, summed over every query, dynamic ones included) is refused, naming the longest stream
  that never prunes at that size.

Its offline mode (``offline_reconstruction``: the first pair and each next view picked by the confidence averaged
over all pixels, dynamic ones included) is refused under a block, naming ``model(frames)``.

The two memory methods are methods of a subclass of upstream's ``SpatialMemory`` that ``Spann3R.forward`` constructs while the block
is open (the name in its module replaced, put back on exit); every other method is upstream's.
"""

from __future__ import annotations

import contextlib

import torch

from maskattn.errors import MaskAttnError
from maskattn.masking import origins
from maskattn.masking.adapters import generic
from maskattn.masking.adapters.base import ModelPlan, dynamic_tokens

HEADS = ("downstream_head1", "downstream_head2")


def matches(model) -> bool:
    return type(model).__module__.startswith("spann3r.") and hasattr(model, "dust3r") and hasattr(model, "value_encoder")


def plan(model) -> ModelPlan:
    heads = {f"dust3r.{n}": getattr(model.dust3r, n) for n in HEADS if hasattr(model.dust3r, n)}
    return ModelPlan("spann3r", generic.sites_of(model), None, heads=heads, input_hooks=[(model, _needs_heads)],
                     scopes=[_memory])


def _needs_heads(args, kwargs, session) -> None:
    named = {id(m) for m in (getattr(session.model.dust3r, n, None) for n in HEADS) if m is not None}
    if not named <= set(session.heads):
        raise MaskAttnError(
            "heads=True for Spann3R: each frame's memory value is computed from the pts3d its DPT head predicts, and "
            "the DPT heads convolve across patch tokens, so under the plain block the static tokens' memory values "
            "would carry dynamic content into every later frame",
            got=f"heads={sorted(session.heads.values()) or False}",
            fix="pass heads=True (mask_dynamic(model, masks, heads=True); maskattn verify --heads)")


@contextlib.contextmanager
def _memory(session):
    model = session.model
    g = type(model).forward.__globals__  # spann3r.model's namespace, where forward looks up SpatialMemory
    upstream = g["SpatialMemory"]

    class SpatialMemory(upstream):  # type: ignore[misc, valid-type]
        __doc__ = f"Upstream's SpatialMemory under a maskattn block ({__name__})."

        def check_sim(self, feat_k, thresh=0.7):
            if self.mem_k is None or thresh == 1.0:
                return False
            mean = self.static_mean_corr(feat_k)
            if mean.max() > thresh:
                print("Similarity detected:", mean.max())
                return True
            return False

        def static_mean_corr(self, feat_k):
            """(B, T): upstream's mean cosine similarity of ``feat_k``'s tokens to each working-memory frame's, over
            the patches static in both (-inf where none is)."""
            wm = self.mem_k[:, -self.wm * self.num_patches:]
            where = "Spann3R's SpatialMemory.check_sim: "
            static = ~dynamic_tokens(session, feat_k, where + "the frame's key")[:, None] \
                & ~dynamic_tokens(session, wm, where + "the working memory").reshape(wm.shape[0], -1, self.num_patches)
            wm = wm.reshape(wm.shape[0], -1, self.num_patches, wm.shape[-1])
            corr = torch.einsum("bpc,btpc->btp", torch.nn.functional.normalize(feat_k, p=2, dim=-1),
                                torch.nn.functional.normalize(wm, p=2, dim=-1))
            if bool(static.all()):
                return torch.mean(corr, dim=-1)  # no dynamic token: upstream's own expression
            s = static.to(corr.device)
            n = s.sum(-1)
            return torch.where(n > 0, (corr * s).sum(-1) / n.clamp(min=1), torch.full_like(corr[..., 0], -torch.inf))

        def memory_prune(self):
            longest = 6 + self.long_mem_size // max(1, self.num_patches or 1)
            raise MaskAttnError(
                "a Spann3R stream short enough that its memory never prunes: the pruning keeps the memory tokens "
                "that received the most attention, summed over every query, dynamic ones included, so which static "
                "tokens it keeps would depend on dynamic pixels",
                got=f"more than {self.long_mem_size} long-term memory tokens ({self.num_patches} per frame)",
                fix=f"run at most {longest} frames per forward at this image size")

    hooks = [h.register_forward_hook(_clear_origins) for i, h in
             ((id(m), m) for m in (getattr(model.dust3r, n, None) for n in HEADS) if m is not None)
             if i in session.heads]
    def refused(name):
        def method(*args, **kwargs):
            raise MaskAttnError(
                "Spann3R's online forward, model(frames), under a block",
                got=f"model.{name}: the offline mode picks the first pair and each next view by the confidence "
                    "averaged over all pixels, dynamic ones included, so which frames it pairs would depend on "
                    "dynamic pixels",
                fix="call model(frames) inside the block, or run the offline mode without one")
        return method

    guarded = ("offline_reconstruction", "find_next_best_view", "find_initial_pair")
    own = {n: vars(model)[n] for n in guarded if n in vars(model)}
    for n in guarded:
        setattr(model, n, refused(n))
    g["SpatialMemory"] = SpatialMemory
    try:
        yield
    finally:
        g["SpatialMemory"] = upstream
        for n in guarded:
            delattr(model, n)
        for n, v in own.items():
            setattr(model, n, v)
        for h in hooks:
            h.remove()


def _clear_origins(module, args, out) -> None:
    """A head whose every patch-token input was neutralised (its pre-hook refuses otherwise) computed its outputs from
    static content only: they hold no dynamic content, so nothing read from them needs a key mask."""
    for t in out.values() if isinstance(out, dict) else ():
        if isinstance(t, torch.Tensor):
            origins.put(t, None)
