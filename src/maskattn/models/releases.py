"""The released weights of the seven pointmap families, read through ``maskattn.recon.weights`` and checked.

What each ``--checkpoint`` may be (upstream's release formats; every tensor read by safetensors or
``torch.load(weights_only=True)``, nothing in a file ever runs):

- DUSt3R / MASt3R / MonST3R: (a) a ``PyTorchModelHubMixin`` folder (``config.json`` of constructor kwargs +
  ``model.safetensors``), built as ``from_pretrained`` builds it (``cls(**config)``); (b) upstream's training
  ``.pth`` ``{'args': Namespace(model="AsymmetricCroCo3DStereo(...)"), 'model': state}``, which upstream's
  ``load_model`` reads with ``eval``: here the string is *parsed* (``parse_model_string``: one call of the
  family's class, keyword arguments of literals only), upstream's own rewrites applied (``ManyAR_PatchEmbed`` →
  ``PatchEmbedDust3R``; ``landscape_only=False``), the pickle read with ``argparse.Namespace`` the one class
  allowed; (c) the converted form: a folder with ``config.json`` ``{"model": "<the args string>"}`` and
  ``model.safetensors`` (for a ``.pth`` whose args the safe reader refuses).
- CUT3R: (b) or (c) with ``ARCroco3DStereo(ARCroco3DStereoConfig(...))``; a Hydra run's args (an OmegaConf
  ``DictConfig``) are refused with the two-line conversion to (c).
- Fast3R: (a) only, its three nested dicts (``encoder_args``, ``decoder_args``, ``head_args``) checked.
- StreamVGGT: a plain state dict of ``StreamVGGT()`` (full size).
- Spann3R: ``spann3r.pth`` (``{'model': state, 'optimizer', 'scaler', 'args', 'epoch'}``); its DUSt3R is built as
  the 512-dpt release (``landscape_only=True``, ``spann3r/model.py:222``) instead of loaded, then ``model`` loads
  strictly over all of it (its ``dust3r.*`` keys included).

Every set of constructor arguments is checked against an allow-list (``check_kwargs``): a key the constructor
does not take, or a value outside the released range (no config builds more than the release; small ones are
fine), is refused before anything is built; the build runs with the network closed (``recon.offline``).

Why one file: it is the one place where a released file's own words (an args string, a config) decide what gets
built; the parser, the allow-lists and the per-family builders are one safety argument, read and reviewed together.

Example::

    >>> parse_model_string("AsymmetricCroCo3DStereo(img_size=(512, 512), depth_mode=('exp', -inf, inf))",
    ...                    "dust3r")
    ('AsymmetricCroCo3DStereo', {'img_size': (512, 512), 'depth_mode': ('exp', -inf, inf)})
    >>> parse_model_string("__import__('os').system('x')", "dust3r")
    Traceback (most recent call last):
    ...
    maskattn.errors.MaskAttnError: a dust3r args.model string: one call AsymmetricCroCo3DStereo(key=literal, ...); got a call of __import__('os').system
"""

from __future__ import annotations

import ast
import contextlib
import copy
import dataclasses
import io
import os
import warnings
from pathlib import Path

import torch

from maskattn.errors import MaskAttnError

__all__ = ["CLASSES", "parse_model_string", "load_model_rewrites", "check_kwargs", "load_family"]

INF = float("inf")
# family -> (the class its args.model string calls, the inner config class or None)
CLASSES = {"dust3r": ("AsymmetricCroCo3DStereo", None), "monst3r": ("AsymmetricCroCo3DStereo", None),
           "mast3r": ("AsymmetricMASt3R", None), "cut3r": ("ARCroco3DStereo", "ARCroco3DStereoConfig")}


# ------------------------------------------------------------------ the args string, parsed (never eval)
def _literal(node, family: str, text: str):
    """A literal of the args string: str / int / float / bool / None, ``inf``, ``-x``, tuples and lists of them."""
    if isinstance(node, ast.Constant) and isinstance(node.value, (str, int, float, bool, type(None))):
        return node.value
    if isinstance(node, ast.Name) and node.id == "inf":
        return INF
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _literal(node.operand, family, text)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_literal(e, family, text) for e in node.elts)
    raise MaskAttnError(f"a {family} args.model string of literal keyword values (numbers, strings, bools, tuples, inf)",
                        got=f"{ast.get_source_segment(text, node) or type(node).__name__!s:.80}",
                        fix="give the checkpoint upstream's training wrote (or its converted folder)")


def _call(node, name: str, family: str, text: str, inner: str | None = None) -> dict:
    expected = f"a {family} args.model string: one call {name}(key=literal, ...)"
    if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Name):
        what = ast.get_source_segment(text, node.func if isinstance(node, ast.Call) else node) or type(node).__name__
        raise MaskAttnError(expected, got=f"a call of {what}"[:120] if isinstance(node, ast.Call) else f"{what}"[:120])
    if node.func.id != name:
        raise MaskAttnError(expected, got=f"a call of {node.func.id}", fix=f"give a {family} checkpoint")
    kwargs = {}
    if inner is not None:  # CUT3R: ARCroco3DStereo(ARCroco3DStereoConfig(...)), nothing else
        if len(node.args) != 1 or node.keywords:
            raise MaskAttnError(f"a {family} args.model string {name}({inner}(...))",
                                got=(ast.get_source_segment(text, node) or "")[:120])
        return _call(node.args[0], inner, family, text)
    if node.args:
        raise MaskAttnError(expected, got=f"{len(node.args)} positional argument(s)")
    for k in node.keywords:
        if k.arg is None:
            raise MaskAttnError(expected, got="**" + (ast.get_source_segment(text, k.value) or "")[:80])
        if k.arg in kwargs:
            raise MaskAttnError(expected, got=f"{k.arg} given twice")
        kwargs[k.arg] = _literal(k.value, family, text)
    return kwargs


def parse_model_string(text, family: str) -> tuple[str, dict]:
    """``(class name, kwargs)`` of an upstream ``args.model`` string, parsed with ``ast`` (never evaluated)."""
    if family not in CLASSES:
        raise MaskAttnError(f"a family whose checkpoints carry an args.model string ({', '.join(CLASSES)})",
                            got=repr(family))
    name, inner = CLASSES[family]
    if not isinstance(text, str) or len(text) > 10_000:
        raise MaskAttnError(f"a {family} args.model string", got=type(text).__name__ if not isinstance(text, str)
                            else f"{len(text)} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        raise MaskAttnError(f"a {family} args.model string that parses", got=f"{err.msg}: {text[:80]!r}") from err
    return name, _call(tree.body, name, family, text.strip(), inner)


def load_model_rewrites(kwargs: dict) -> dict:
    """Upstream's ``load_model`` edits of the string, on the parsed kwargs: ``ManyAR_PatchEmbed`` →
    ``PatchEmbedDust3R`` (it is only for batches of mixed aspect ratios), ``landscape_only=False``.

    >>> load_model_rewrites({"patch_embed_cls": "ManyAR_PatchEmbed", "landscape_only": True})
    {'patch_embed_cls': 'PatchEmbedDust3R', 'landscape_only': False}
    """
    out = dict(kwargs)
    if out.get("patch_embed_cls") == "ManyAR_PatchEmbed":
        out["patch_embed_cls"] = "PatchEmbedDust3R"
    out["landscape_only"] = False
    return out


# ------------------------------------------------------------------ allow-lists
def _int(lo, hi, what=""):
    return (lambda v: isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi,
            f"an integer from {lo} to {hi}{what}")


def _one_of(*values):
    return (lambda v: any(type(v) is type(x) and v == x for x in values), " or ".join(repr(x) for x in values))


def _mode(*values):
    want = tuple(values)
    return (lambda v: isinstance(v, (tuple, list)) and len(v) == len(want) and all(
        type(a) in (int, float) and type(b) in (int, float) and float(a) == float(b) if not isinstance(b, str) else a == b
        for a, b in zip(v, want)), repr(want))


def _img_size(hi=512):
    def test(v):
        vs = [v] if isinstance(v, int) else list(v) if isinstance(v, (tuple, list)) and len(v) == 2 else None
        return vs is not None and all(isinstance(x, int) and not isinstance(x, bool) and 16 <= x <= hi and x % 16 == 0
                                      for x in vs)
    return test, f"an integer or two from 16 to {hi}, multiples of 16 (512 or 224 released)"


_BOOL = (lambda v: isinstance(v, bool), "true or false")
_CROCO = {
    "img_size": _img_size(), "patch_size": _one_of(16), "enc_embed_dim": _int(1, 1024, " (1024 released)"),
    "enc_depth": _int(1, 24), "enc_num_heads": _int(1, 16), "dec_embed_dim": _int(1, 768, " (768 released)"),
    "dec_depth": _int(1, 12), "dec_num_heads": _int(1, 12), "mlp_ratio": _one_of(4, 4.0), "pos_embed": _one_of("RoPE100"),
    "depth_mode": _mode("exp", -INF, INF), "conf_mode": _mode("exp", 1, INF), "freeze": _one_of("none", "mask", "encoder"),
    "landscape_only": _BOOL, "patch_embed_cls": _one_of("PatchEmbedDust3R", "ManyAR_PatchEmbed"),
}
SPECS = {
    "dust3r": {**_CROCO, "output_mode": _one_of("pts3d"), "head_type": _one_of("linear", "dpt")},
    "monst3r": {**_CROCO, "output_mode": _one_of("pts3d"), "head_type": _one_of("linear", "dpt")},
    "mast3r": {**_CROCO, "output_mode": _one_of("pts3d+desc24"), "head_type": _one_of("catmlp+dpt"),
               "desc_mode": _one_of("norm"), "two_confs": _BOOL, "desc_conf_mode": _mode("exp", 0, INF)},
    "cut3r": {**_CROCO, "head_type": _one_of("linear", "dpt"), "output_mode": _one_of("pts3d+pose"),
              "pose_mode": _mode("exp", -INF, INF), "ray_enc_depth": _int(1, 2), "state_size": _int(1, 768),
              "local_mem_size": _int(1, 256), "state_pe": _one_of("2d", "1d", "none"), "state_dec_num_heads": _int(1, 16),
              "depth_head": _BOOL, "rgb_head": _BOOL, "pose_conf_head": _BOOL,
              "pose_head": (lambda v: v is True, "true (the reconstructor reads camera_pose)")},
    "fast3r.encoder_args": {
        "encoder_type": (lambda v: v == "croco", "'croco' ('dino_v2' would torch.hub.load its code and weights)"),
        "img_size": _img_size(), "patch_size": _one_of(16), "patch_embed_cls": _one_of("PatchEmbedDust3R", "ManyAR_PatchEmbed"),
        "embed_dim": _int(1, 1024), "num_heads": _int(1, 16), "depth": _int(1, 24), "mlp_ratio": _one_of(4, 4.0),
        "pos_embed": _one_of("RoPE100"), "attn_implementation": _one_of("pytorch_naive", "flash_attention")},
    "fast3r.decoder_args": {
        "decoder_type": _one_of("fast3r"), "random_image_idx_embedding": _BOOL, "enc_embed_dim": _int(1, 1024),
        "embed_dim": _int(1, 1024), "num_heads": _int(1, 16), "depth": _int(1, 24), "mlp_ratio": _one_of(4, 4.0),
        "qkv_bias": _BOOL, "drop": _one_of(0, 0.0), "attn_drop": _one_of(0, 0.0),
        "attn_implementation": _one_of("pytorch_naive", "flash_attention"), "attn_bias_for_inference_enabled": _BOOL},
    "fast3r.head_args": {
        "head_type": _one_of("dpt"), "output_mode": _one_of("pts3d"), "landscape_only": _BOOL,
        "depth_mode": _mode("exp", -INF, INF), "conf_mode": _mode("exp", 1, INF), "patch_size": _one_of(16),
        "with_local_head": (lambda v: v is True, "true (the reconstructor reads pts3d_local)")},
}


def check_kwargs(family: str, kwargs: dict, where: str = "config") -> None:
    """Refuse (``MaskAttnError``) constructor kwargs outside ``SPECS[family]``: an unknown key or an out-of-range
    value, named.

    >>> check_kwargs("dust3r", {"enc_depth": 24, "head_type": "dpt"})
    >>> check_kwargs("dust3r", {"enc_depth": 48})
    Traceback (most recent call last):
    ...
    maskattn.errors.MaskAttnError: a dust3r config of released constructor arguments; got enc_depth = 48 (it must be an integer from 1 to 24). Fix: give the released checkpoint (or one its training wrote)
    """
    spec = SPECS[family]
    if not isinstance(kwargs, dict):
        raise MaskAttnError(f"a {family} {where} of constructor arguments (an object)", got=type(kwargs).__name__)
    for key, value in kwargs.items():
        if key not in spec:
            raise MaskAttnError(f"a {family} {where} of constructor arguments ({', '.join(spec)})", got=f"key {key!r}",
                                fix="remove it, or give the released checkpoint")
        test, what = spec[key]
        if not test(value):
            raise MaskAttnError(f"a {family} config of released constructor arguments",
                                got=f"{key} = {value!r:.80} (it must be {what})",
                                fix="give the released checkpoint (or one its training wrote)")


def _fast3r_check(config: dict) -> None:
    if not isinstance(config, dict) or set(config) - {"encoder_args", "decoder_args", "head_args", "freeze"} or \
            not {"encoder_args", "decoder_args", "head_args"} <= set(config):
        raise MaskAttnError("a fast3r config.json of encoder_args, decoder_args, head_args (and freeze)",
                            got=f"keys {sorted(config) if isinstance(config, dict) else type(config).__name__}",
                            fix="give the folder Fast3R's save_pretrained wrote (the release)")
    if config.get("freeze", "none") not in ("none", "encoder"):
        raise MaskAttnError("fast3r freeze 'none' or 'encoder'", got=repr(config["freeze"]))
    for part in ("encoder_args", "decoder_args", "head_args"):
        check_kwargs(f"fast3r.{part}", config[part], where=f"config.json {part}")
    if "random_image_idx_embedding" not in config["decoder_args"]:
        raise MaskAttnError("fast3r decoder_args with random_image_idx_embedding", got="absent")


# ------------------------------------------------------------------ reading
def _tupled(v):
    return tuple(_tupled(x) for x in v) if isinstance(v, (list, tuple)) else v


def read_croco_like(checkpoint, family: str) -> tuple[str, dict, dict]:
    """``(how, kwargs, state)`` of a DUSt3R / MASt3R / MonST3R / CUT3R checkpoint (module notes: (a), (b), (c));
    ``how`` is ``"hub-folder"``, ``"pth"`` or ``"converted"``. Kwargs checked, upstream's rewrites applied to (b)/(c)."""
    from maskattn.recon.weights import read_hub_folder, read_release

    p = Path(checkpoint).expanduser()
    if p.is_dir():
        config, state = read_hub_folder(p, family)
        if set(config) == {"model"}:
            how, text = "converted", config["model"]
        elif family == "cut3r":
            raise MaskAttnError("a CUT3R folder holding config.json {\"model\": \"ARCroco3DStereo(...)\"} and "
                                "model.safetensors", got=f"config keys {sorted(config)[:5]}", fix=_CONVERT)
        else:
            check_kwargs(family, {k: _tupled(v) for k, v in config.items()}, "config.json")
            return "hub-folder", config, state
    else:
        state, text = read_release(p, family)
        how = "pth"
        if text is None:
            raise MaskAttnError(f"a {family} training checkpoint {{'args': Namespace(model='...'), 'model': state}}",
                                got=f"{p.name}: no args.model string", fix=_CONVERT)
    _, kwargs = parse_model_string(text, family)
    check_kwargs(family, kwargs, "args.model")
    return how, load_model_rewrites(kwargs), state


_CONVERT = ("give upstream's .pth, or convert it: safetensors.torch.save_file({k: v.clone() for k, v in "
            "ckpt['model'].items()}, 'DIR/model.safetensors'); json.dump({'model': ckpt['args'].model}, open('DIR/config.json', 'w')) and pass DIR")


# ------------------------------------------------------------------ building
def _built(family: str, make, where):
    """``make()`` with the network closed, seeded, upstream's prints silenced; its errors as ``MaskAttnError``."""
    from maskattn.recon.offline import offline
    from maskattn.recon.weights import _BUILD_ERRORS, _first_line

    try:
        with torch.random.fork_rng(), offline(f"{family} from {where}"), warnings.catch_warnings(), \
                contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.manual_seed(0)  # (every tensor is then replaced by the checkpoint's)
            return make()
    except MaskAttnError:
        raise
    except _BUILD_ERRORS as err:
        raise MaskAttnError(f"{family} constructor arguments its code builds", got=f"{where}: {_first_line(err)}",
                            fix="give the released checkpoint") from err


def _dec_blocks2(state: dict) -> dict:
    """Upstream's ``AsymmetricCroCo3DStereo.load_state_dict``: a state without ``dec_blocks2`` gets ``dec_blocks``'."""
    if any(k.startswith("dec_blocks2") for k in state):
        return state
    out = dict(state)
    out.update({k.replace("dec_blocks", "dec_blocks2", 1): v for k, v in state.items() if k.startswith("dec_blocks")})
    return out


def _croco_model(family: str, checkpoint):
    from maskattn.recon.weights import load_weights

    how, kwargs, state = read_croco_like(checkpoint, family)
    model = build_release(family, kwargs, checkpoint)
    load_weights(model, _dec_blocks2(state), family=family, path=checkpoint)
    return model.eval(), how


def build_release(family: str, kwargs: dict | None = None, where="the release's arguments"):
    """The architecture of ``family``'s release (random weights, offline, seeded; not yet loaded): ``kwargs`` are the
    checked, rewritten constructor arguments ``read_croco_like`` returns for the CroCo line and CUT3R (CUT3R's are
    its config's), or None for StreamVGGT (``StreamVGGT()``) and Spann3R (``Spann3R`` around ``SPANN3R_DUST3R``).
    Under ``with torch.device("meta")`` it builds the full size without allocating (tests/test_release_builds.py)."""
    from maskattn.models.croco import _import_model_module, _own_modules, checkout

    if family in ("dust3r", "mast3r", "monst3r"):
        path = checkout(family)
        with _own_modules(path):
            mod, _ = _import_model_module(family, path)
            cls = getattr(mod, CLASSES[family][0])
            return _built(family, lambda: cls(**copy.deepcopy(kwargs)), where)
    if family == "cut3r":
        from maskattn.models.cut3r import _import, checkout as cut3r_checkout

        path = cut3r_checkout()
        with _own_modules(os.path.join(path, "src")):
            M = _import(path)
            return _built("cut3r", lambda: M.ARCroco3DStereo(M.ARCroco3DStereoConfig(**copy.deepcopy(kwargs))), where)
    if family == "streamvggt":
        from maskattn.models.streamvggt import _import, checkout as sv_checkout

        root = sv_checkout()
        with _own_modules(root, extra=("streamvggt",)):
            mod, _ = _import(root)
            return _built("streamvggt", lambda: mod.StreamVGGT(), where)  # img_size=518, patch 14, embed_dim 1024
    if family == "spann3r":
        from maskattn.models.family import _patched
        from maskattn.models.spann3r import _import, checkout as s3_checkout

        kw = kwargs or SPANN3R_DUST3R
        with _own_modules(s3_checkout(), extra=("spann3r",)):
            mod, _ = _import()
            d3 = mod.AsymmetricCroCo3DStereo

            def make():
                with _patched(d3, from_pretrained=classmethod(lambda cls, name, **k: cls(**kw))):  # built, not loaded
                    return mod.Spann3R(dus3r_name="(built as DUSt3R 512 dpt)", use_feat=False)

            return _built("spann3r", make, where)
    raise MaskAttnError("a pointmap family with a release architecture (dust3r, mast3r, monst3r, cut3r, streamvggt, "
                        "spann3r; Fast3R's is its hub folder's config)", got=repr(family))


def _cut3r_model(checkpoint):
    from maskattn.models.cut3r import _RoPE2D
    from maskattn.recon.weights import load_weights

    how, kwargs, state = read_croco_like(checkpoint, "cut3r")
    model = build_release("cut3r", kwargs, checkpoint)
    load_weights(model, state, family="cut3r", path=checkpoint)
    rope = _RoPE2D(float(kwargs.get("pos_embed", "RoPE100")[4:]))  # as build_cut3r: any position, CUDA or not
    model.rope = rope
    for m in model.modules():
        if getattr(m, "rope", None) is not None and m is not model:
            m.rope = rope
    return model.eval(), how


def _fast3r_model(checkpoint):
    from maskattn.models.croco import _own_modules
    from maskattn.models.fast3r import _import, checkout
    from maskattn.recon.weights import read_hub_folder, load_weights

    p = Path(checkpoint).expanduser()
    if not p.is_dir():
        raise MaskAttnError("a Fast3R release folder (config.json + model.safetensors, as Fast3R.save_pretrained "
                            "writes it)", got=f"{p.name} (a file)" if p.is_file() else f"{p} (missing)",
                            fix="huggingface-cli download jedyang97/Fast3R_ViT_Large_512 --local-dir DIR; pass DIR")
    config, state = read_hub_folder(p, "fast3r")
    _fast3r_check(config)
    path = checkout()
    with _own_modules(path, extra=("fast3r",)):
        F = _import(path)
        model = _built("fast3r", lambda: F.Fast3R(**copy.deepcopy(config)), p)
    load_weights(model, state, family="fast3r", path=p)
    return model.eval(), "hub-folder"


def _streamvggt_model(checkpoint):
    from maskattn.recon.weights import load_weights, read_weights

    state = read_weights(checkpoint, "streamvggt")  # checked before the full-size build, which takes a while
    model = build_release("streamvggt", None, checkpoint)
    load_weights(model, state, family="streamvggt", configuration="full-size", path=checkpoint)
    return model.eval(), "state-dict"


# DUSt3R's 512 dpt release, which Spann3R's constructor loads. landscape_only=True is what upstream ends up with:
# spann3r/model.py:222 calls AsymmetricCroCo3DStereo.from_pretrained(dus3r_name, landscape_only=True); for a file,
# spann3r/dust3r/model.py:85-87 passes kw['landscape_only'] on to load_model, whose lines 36-44 first rewrite the
# string to landscape_only=False (as every load_model does) and then, landscape_only being true, back to True.
# (tests/test_pointmap_checkpoints.py compares portrait and landscape outputs with upstream's demo loading.)
SPANN3R_DUST3R = dict(pos_embed="RoPE100", patch_embed_cls="PatchEmbedDust3R", img_size=(512, 512), head_type="dpt",
                      output_mode="pts3d", depth_mode=("exp", -INF, INF), conf_mode=("exp", 1, INF), enc_embed_dim=1024,
                      enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12,
                      landscape_only=True)


def _spann3r_model(checkpoint, dust3r_kwargs=None):
    from maskattn.recon.weights import load_weights, read_release

    state, _ = read_release(checkpoint, "spann3r")  # its 'model'; optimiser, scaler, args, epoch unread
    model = build_release("spann3r", dust3r_kwargs, checkpoint)
    load_weights(model, state, family="spann3r", path=checkpoint)
    return model.eval(), "pth"


def load_family(name: str, checkpoint, family):
    """``(family with the loaded model, how)``: ``family`` (``upstream.build(name)``'s ``Family``: its ``run`` and
    ``inputs`` take any model of the architecture) with ``model`` replaced by the checkpoint's, in eval mode."""
    if name in ("dust3r", "mast3r", "monst3r"):
        model, how = _croco_model(name, checkpoint)
    elif name == "cut3r":
        model, how = _cut3r_model(checkpoint)
    elif name == "fast3r":
        model, how = _fast3r_model(checkpoint)
    elif name == "streamvggt":
        model, how = _streamvggt_model(checkpoint)
    elif name == "spann3r":
        model, how = _spann3r_model(checkpoint)
    else:
        raise MaskAttnError("a pointmap family", got=repr(name))
    return dataclasses.replace(family, model=model, notes=tuple(family.notes) + (f"weights: {how}",)), how

