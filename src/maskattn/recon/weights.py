"""Checked weights loading: nothing in a weights file or folder runs, and every bad one is a ``MaskAttnError``.

Why one file: every ``--checkpoint`` of every family passes the same three gates — read (tensors only), check
against the model (names, shapes, dtypes, tied groups), copy — and one loader is what makes "nothing runs from
data" checkable in one place; the offline guard for building a family lives in ``recon.offline``.

Every ``--checkpoint`` of ``reconstruct`` and ``segment`` comes through here:

- ``read_weights(path, family)``: a ``.safetensors`` file (read by safetensors: tensors only), or a
  ``.pt`` / ``.pth`` / ``.bin`` / ``.ckpt`` torch file read with ``torch.load(weights_only=True)`` (its
  unpickler builds tensors and containers only; a pickle that names any other callable is refused, never
  run). ``{"model": state}`` (SAM2's and SAM3's layout) is unwrapped. Anything else is refused, with the fix.
- ``read_hub_folder(folder, family)``: a hub-style folder (``config.json`` + ``*.safetensors``) read by its
  JSON config and its safetensors files only; a folder with only pickled weights, or whose config names
  a file to load (``pretrained_checkpoint_path``: MapAnything's ``__init__`` would unpickle it), is refused.
- ``load_weights(model, state, ...)``: the state checked against the model before anything is copied —
  missing, unexpected and mismatched keys (first few of each, with shapes) and dtypes (a float tensor of
  the model only from float weights; int32 weights are refused) — then ``load_state_dict(strict=True)``.
- ``checkpoint_digest(path)``: SHA-256 of the file's contents (of a folder: of the files that are read),
  cached by path, size and mtime; ``load_weights`` tags the model with it (``checkpoint_sha256``) so a
  chunk's provenance identifies the weights by content, whatever their size.

Example::

    >>> import torch, tempfile, pathlib
    >>> from safetensors.torch import save_file
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "w.safetensors"
    >>> net = torch.nn.Linear(2, 3)
    >>> save_file(net.state_dict(), str(p))
    >>> state = read_weights(p, "toy")
    >>> load_weights(torch.nn.Linear(2, 3), state, family="toy", path=p).checkpoint_sha256 == checkpoint_digest(p)
    True
    >>> try:
    ...     load_weights(torch.nn.Linear(2, 4), state, family="toy", path=p)
    ... except MaskAttnError as err:
    ...     print(err.got)
    w.safetensors: 2 mismatched shapes (first: bias (3,) in the file, (4,) in the model; weight (3, 2) in the file, (4, 2) in the model)
"""

from __future__ import annotations

import hashlib
import json
import re
import warnings
from pathlib import Path

import torch

from maskattn.errors import MaskAttnError

__all__ = ["read_weights", "read_release", "read_hub_folder", "load_weights", "model_from_folder", "hub_snapshot", "checkpoint_digest",
           "is_local_path", "hub_id", "tied_names", "TORCH_SUFFIXES", "CONVERT_FIX", "KNOWN_HUB_IDS"]

TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")
CONVERT_FIX = ("convert it to safetensors where it was made (safetensors.torch.save_file(model.state_dict(), "
               "'weights.safetensors')) and pass that file")
OMEGACONF_FIX = ("its args are an OmegaConf DictConfig (a Hydra run), which torch.load(weights_only=True) does not build: "
                 "convert it where it was made — ckpt = torch.load(f, weights_only=False); "
                 "safetensors.torch.save_file({k: v.clone() for k, v in ckpt['model'].items()}, "
                 "'DIR/model.safetensors'); "
                 "json.dump({'model': ckpt['args'].model}, open('DIR/config.json', 'w')) — and pass DIR")
_FIRST = 5  # names listed per kind of mismatch
_HUB_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*$")
_FILE_KEY = re.compile(r"(checkpoint|ckpt|weights?_path|pretrained_path|state_dict_path)", re.I)
_digests: dict[str, tuple[tuple, str]] = {}


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0][:200]}" if text else type(err).__name__


def _bad(family: str, what: str, path, got: str, fix: str = CONVERT_FIX) -> MaskAttnError:
    return MaskAttnError(f"{family} weights: {what}", got=f"{Path(path).name}: {got}" if path is not None else got,
                         fix=fix)


KNOWN_HUB_IDS = ("facebook/map-anything",)  # the release a bare owner/name may name; any other is written hf:owner/name


def hub_id(text) -> str | None:
    """The hub repo ``text`` names, or None when it names a local path.

    A hub repo is ``hf:owner/name``, or one of ``KNOWN_HUB_IDS`` written bare when no such local path exists.
    Anything else — ``runs/ckpt`` included, which has the shape of a hub id — is a local path, so a mistyped
    or missing local folder is refused as missing, never sent to a hub.

    >>> hub_id("facebook/map-anything"), hub_id("hf:owner/name"), hub_id("owner/name"), hub_id("./facebook/map-anything")
    ('facebook/map-anything', 'owner/name', None, None)
    """
    text = str(text)
    if text.startswith("hf:"):
        repo = text[3:]
        if not _HUB_ID.match(repo) or repo.endswith((".safetensors", ".json") + TORCH_SUFFIXES):
            raise MaskAttnError("a hub repo written hf:owner/name", got=repr(text), fix="e.g. hf:facebook/map-anything")
        return repo
    if text in KNOWN_HUB_IDS and not Path(text).exists():
        return text
    return None


def is_local_path(text) -> bool:
    """Whether ``text`` names something on this machine (everything but what ``hub_id`` reads as a hub repo);
    such a name is never sent to a hub.

    >>> is_local_path("facebook/map-anything"), is_local_path("runs/ckpt"), is_local_path("w.pt")
    (False, True, True)
    """
    return hub_id(text) is None


def read_weights(path, family: str, configuration: str | None = None) -> dict:
    """The ``{name: tensor}`` state of a local weights file, read without running anything in it.

    ``.safetensors`` by safetensors; ``.pt`` / ``.pth`` / ``.bin`` / ``.ckpt`` by ``torch.load(weights_only=True)``.
    ``{"model": state}`` is unwrapped. Refused (``MaskAttnError``): a missing path, another suffix, a file either
    reader refuses (empty, truncated, not weights, a pickle of anything but tensors), a state that is not a flat
    dict of named tensors.
    """
    state, _ = _read(path, family, configuration, False)
    return state


def _torch_file(p: Path, where: str, fmt: str, namespace: bool):
    """``torch.load(weights_only=True)`` of ``p``; with ``namespace``, ``argparse.Namespace`` allowed too."""
    import argparse
    import contextlib

    allowed = torch.serialization.safe_globals([argparse.Namespace]) if namespace else contextlib.nullcontext()
    try:
        with warnings.catch_warnings(), allowed:  # its note on pickle protocols: the refusal below says what matters
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            return torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as err:  # includes what weights_only refuses: nothing in the pickle ran
        msg = _unpickling(err)
        fix = OMEGACONF_FIX if "omegaconf" in str(err).lower() else CONVERT_FIX
        raise _bad(where, f"{fmt} readable with torch.load(weights_only=True)", p, msg, fix=fix) from err


def read_release(path, family: str) -> tuple[dict, str | None]:
    """``(state, model string)`` of an upstream training checkpoint ``{'args': Namespace(model="Cls(...)", ...),
    'model': state, ...}`` (DUSt3R's, MASt3R's, MonST3R's, CUT3R's and Spann3R's ``.pth`` releases): read by
    ``torch.load(weights_only=True)`` with ``argparse.Namespace`` the one class its unpickler may build besides
    tensors and containers (optimiser and scaler states are plain containers). The model string is
    ``args.model`` when ``args`` is a Namespace holding a string there, else None; it is returned as text —
    parsing it (never ``eval``) is the caller's (``maskattn.models.releases``). A plain state dict, or a
    ``.safetensors`` file, reads too (model string None)."""
    return _read(path, family, None, True)


def _read(path, family: str, configuration, namespace: bool):
    p = Path(path)
    where = f"{family}" + (f" ({configuration})" if configuration else "")
    if not p.is_file():
        raise MaskAttnError(f"a local weights file for {where} (.safetensors, or a torch state dict "
                            f"{' / '.join(TORCH_SUFFIXES)})", got=repr(str(path)) + (" (a folder)" if p.is_dir() else ""),
                            fix="download the released weights first; no hub ids are loaded here")
    digest = checkpoint_digest(p)
    if p.suffix == ".safetensors":
        fmt = "a safetensors file"
        try:
            from safetensors.torch import load_file

            state = load_file(str(p))
        except Exception as err:  # empty, truncated, garbage header: refused, never a traceback
            raise _bad(where, f"{fmt} that safetensors reads", p, _first_line(err),
                       fix="download the file again (it is damaged or not safetensors)") from err
    elif p.suffix in TORCH_SUFFIXES:
        fmt = "a torch state dict"
        state = _torch_file(p, where, fmt, namespace)
    else:
        raise _bad(where, f".safetensors or a torch state dict ({', '.join(TORCH_SUFFIXES)})", p,
                   f"suffix {p.suffix or '(none)'!r}")
    model_string = None
    if isinstance(state, dict):
        import argparse

        args = state.get("args")
        if isinstance(args, argparse.Namespace) and isinstance(getattr(args, "model", None), str):
            model_string = args.model
    state = _unwrap(state)
    if not isinstance(state, dict) or not state:
        raise _bad(where, f"{fmt} holding a state dict {{name: tensor}}",
                   p, type(state).__name__ + (" (empty)" if isinstance(state, dict) else ""),
                   fix="save model.state_dict(), not the model or a tensor")
    for k, v in state.items():
        if not isinstance(k, str) or not isinstance(v, torch.Tensor):
            raise _bad(where, "a state dict of named tensors", p, f"entry {k!r} is a {type(v).__name__}",
                       fix="save model.state_dict() alone (no optimiser state or other objects)")
    if checkpoint_digest(p) != digest:
        raise _bad(where, "a file that stays the same while it is read", p, "it changed while being read",
                   fix="wait until it is fully written, then run again")
    return state, model_string


def _unpickling(err: BaseException) -> str:
    """What ``torch.load(weights_only=True)`` refused, without its advice to load with ``weights_only=False``."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    for ln in lines:
        if "GLOBAL" in ln:
            return f"a pickle that calls code ({ln.rstrip('.')}); refused, nothing in it ran"
    detail = next((ln for ln in lines if ln.startswith("Unsupported") or "Unpickler error" in ln and ln[-1] != ":"), None)
    if "Weights only load failed" in str(err):
        return "not a torch state dict: a pickle of other objects, or not a pickle at all" + (f" ({detail})" if detail else "")
    return f"not a torch state dict ({_first_line(err)})"


def _unwrap(state):
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        return state["model"]
    return state


def _scan_config(config, where=""):
    """``(key path, value)`` of each entry of a hub config that names a file to load."""
    if isinstance(config, dict):
        for k, v in config.items():
            key = f"{where}.{k}" if where else str(k)
            if _FILE_KEY.search(str(k)) and v not in (None, "", False, [], {}):
                if not isinstance(v, bool):
                    yield key, v
                    continue
            yield from _scan_config(v, key)
    elif isinstance(config, list):
        for i, v in enumerate(config):
            yield from _scan_config(v, f"{where}[{i}]")
    elif isinstance(config, str) and config.endswith(TORCH_SUFFIXES + (".pkl", ".pickle", ".safetensors")):
        yield where, config


def _hub_files(folder: Path) -> list[Path]:
    """The safetensors files of a hub-style folder: its index's shards, else every ``*.safetensors``."""
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        try:
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise MaskAttnError("a readable model.safetensors.index.json ({\"weight_map\": {name: shard}})",
                                got=f"{index}: {_first_line(err)}", fix="download the folder again") from err
        bad = [s for s in shards if not isinstance(s, str) or Path(s).name != s or not s.endswith(".safetensors")]
        if bad:
            raise MaskAttnError("shards named as .safetensors files of the same folder", got=f"{bad[:_FIRST]} in {index}")
        return [folder / s for s in shards]
    return sorted(folder.glob("*.safetensors"))


def read_hub_folder(folder, family: str) -> tuple[dict, dict]:
    """``(config, state)`` of a hub-style folder: ``config.json`` (JSON) and the tensors of its safetensors files.

    Nothing else in the folder is read: pickled weights (``pytorch_model.bin``) are refused, and so is a config
    that names a file to load (``pretrained_checkpoint_path`` and the like, at any depth), since the model's
    own constructor would read it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MaskAttnError(f"a local folder with {family}'s config.json and *.safetensors weights",
                            got=repr(str(folder)) + (" (a file)" if folder.is_file() else " (missing)"),
                            fix="give the folder the weights were downloaded to (e.g. by huggingface-cli download)")
    cfg_path = folder / "config.json"
    try:
        config = json.loads(cfg_path.read_text())
    except (OSError, ValueError) as err:
        raise MaskAttnError(f"a readable {family} config.json in {folder}", got=_first_line(err),
                            fix="download the folder again") from err
    if not isinstance(config, dict):
        raise MaskAttnError(f"a {family} config.json holding an object of constructor arguments",
                            got=f"{type(config).__name__} in {cfg_path}")
    named = list(_scan_config(config))
    if named:
        raise MaskAttnError(f"a {family} config.json that names no file to load (its weights come from the folder's "
                            "safetensors only)", got=f"{named[0][0]} = {str(named[0][1])[:120]!r} in {cfg_path}",
                            fix=f"set {named[0][0]} to null; the folder's *.safetensors hold the weights")
    files = _hub_files(folder)
    if not files:
        pickles = sorted(p.name for p in folder.iterdir() if p.suffix in TORCH_SUFFIXES)
        raise MaskAttnError(f"{family} weights as *.safetensors in {folder}",
                            got=f"only pickled weights {pickles[:_FIRST]}" if pickles else "no weights file",
                            fix=CONVERT_FIX if pickles else "download the folder's model.safetensors")
    state = {}
    for f in files:
        part = read_weights(f, family)
        clash = sorted(set(part) & set(state))
        if clash:
            raise MaskAttnError("shards with distinct tensor names", got=f"{clash[:_FIRST]} twice ({f.name})")
        state.update(part)
    return config, state


def _shape(t) -> str:
    return str(tuple(int(s) for s in t.shape))


def _listed(names) -> str:
    names = list(names)
    return ", ".join(names[:_FIRST]) + (", …" if len(names) > _FIRST else "")


def tied_names(model: torch.nn.Module) -> list[list[str]]:
    """Groups of state-dict names of ``model`` that are one tensor (same storage, offset, shape and strides),
    as a hub mixin's ``save_pretrained`` (``safetensors.torch.save_model``) stores once, under one of the names."""
    groups: dict[tuple, list[str]] = {}
    for name, t in model.state_dict(keep_vars=True).items():
        if t.device.type == "meta" or t.numel() == 0:
            continue
        key = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)
        groups.setdefault(key, []).append(name)
    return [sorted(g) for g in groups.values() if len(g) > 1]


def _fill_tied(model, state: dict, where: str, path) -> dict:
    """``state`` with each tied group completed from the name the file holds (the file may hold any of them);
    a group stored under two names with different values is refused (which would the model be?)."""
    out = dict(state)
    for group in tied_names(model):
        held = [n for n in group if n in state]
        if not held:
            continue
        first = state[held[0]]
        for other in held[1:]:
            if state[other].shape != first.shape or not torch.equal(state[other], first):
                raise _bad(where, "tied tensors stored with one value", path,
                           f"{held[0]} and {other} are one tensor of the model but differ in the file",
                           fix="save the weights with the model's own save_pretrained or state_dict()")
        for n in group:
            out.setdefault(n, first)
    return out


def load_weights(model: torch.nn.Module, state: dict, *, family: str, configuration: str | None = None,
                 path=None, fix: str | None = None) -> torch.nn.Module:
    """Check ``state`` against ``model`` in full, then ``model.load_state_dict(state, strict=True)``; ``model`` back,
    tagged with ``checkpoint_sha256`` (the digest of ``path``) when ``path`` is given.

    Refused before anything is copied: keys missing from or unexpected in ``state``, a shape that differs, a
    float tensor of the model from non-float weights (int32 …), a non-float buffer from weights of another dtype.
    Tensors the model ties (one tensor under several names, ``tied_names``) may be stored under any one of
    their names, as ``save_pretrained`` stores them; stored under several, the values must be equal.
    Float weights of another float dtype are cast by ``load_state_dict``: bfloat16 / float16 into a float32
    model exactly (every such value is a float32 value).
    ``fix``: what the refusal tells the user to do (default: give the weights of that configuration).
    """
    want = model.state_dict()
    where = family + (f" {configuration}" if configuration else "")
    state = _fill_tied(model, state, where, path)
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    shapes = [f"{k} {_shape(state[k])} in the file, {_shape(want[k])} in the model"
              for k in sorted(set(want) & set(state)) if state[k].shape != want[k].shape]
    dtypes = [f"{k} {str(state[k].dtype).removeprefix('torch.')}" + f" (model {str(want[k].dtype).removeprefix('torch.')})"
              for k in sorted(set(want) & set(state))
              if (want[k].is_floating_point() and not state[k].is_floating_point())
              or (not want[k].is_floating_point() and state[k].dtype != want[k].dtype)]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (first: {_listed(missing)})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (first: {_listed(unexpected)})")
    if shapes:
        parts.append(f"{len(shapes)} mismatched shapes (first: {'; '.join(shapes[:_FIRST])})")
    if dtypes:
        parts.append(f"{len(dtypes)} of a dtype the model cannot take (float weights only; first: {_listed(dtypes)})")
    if parts:
        name = f"{Path(path).name}: " if path is not None else ""
        raise MaskAttnError(f"a state dict of the {where} architecture ({len(want)} tensors)",
                            got=name + "; ".join(parts),
                            fix=fix or f"give the released weights of the {where} configuration")
    try:
        model.load_state_dict(state, strict=True)
    except (RuntimeError, KeyError, TypeError, ValueError) as err:  # pragma: no cover - the checks above cover it
        raise MaskAttnError(f"a state dict of the {where} architecture", got=_first_line(err)) from err
    if path is not None:
        model.checkpoint_sha256 = checkpoint_digest(path)
    return model


def _stat_key(p: Path) -> tuple:
    st = p.stat()
    return (st.st_size, st.st_mtime_ns, st.st_ino)


def _file_digest(p: Path) -> str:
    key = str(p.resolve())
    stat = _stat_key(p)
    cached = _digests.get(key)
    if cached and cached[0] == stat:
        return cached[1]
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 23), b""):
            h.update(block)
    digest = h.hexdigest()
    if _stat_key(p) == stat:  # not cached when it changed while read
        _digests[key] = (stat, digest)
    return digest


def checkpoint_digest(path) -> str:
    """SHA-256 of a weights file's bytes; of a hub-style folder, over the names and digests of ``config.json``
    and its safetensors files (what ``read_hub_folder`` reads). Cached by path, size and mtime, so a file
    replaced in place (other contents, same size) gets its new digest."""
    p = Path(path)
    try:
        if p.is_dir():
            files = [p / "config.json"] + _hub_files(p) if (p / "config.json").is_file() else _hub_files(p)
            h = hashlib.sha256()
            for f in files:
                h.update(f"{f.name}\0{_file_digest(f)}\n".encode())
            return h.hexdigest()
        return _file_digest(p)
    except OSError as err:
        raise MaskAttnError("a readable weights file", got=f"{path}: {_first_line(err)}") from err


def hub_snapshot(repo_id: str, family: str) -> Path:
    """The local folder of hub repo ``repo_id`` (``hf:owner/name``, or a ``KNOWN_HUB_IDS`` entry) holding only its
    ``config.json`` and safetensors files (downloaded when not cached). A name ``hub_id`` reads as a local path
    is refused here, never sent to the hub."""
    repo = hub_id(repo_id)
    if repo is None:
        raise MaskAttnError(f"a hub repo hf:owner/name for {family}, or a local folder that exists", got=repr(repo_id),
                            fix="give the folder holding config.json and *.safetensors (it does not exist here)")
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo, allow_patterns=["config.json", "*.safetensors",
                                                            "model.safetensors.index.json"]))
    except Exception as err:  # offline, unknown repo, …
        raise MaskAttnError(f"the {family} hub repo {repo} downloadable", got=_first_line(err),
                            fix="download it where the network is (huggingface-cli download "
                                f"{repo} --include 'config.json' '*.safetensors' --local-dir DIR) and pass DIR") from err


_BUILD_ERRORS = (TypeError, KeyError, ValueError, AttributeError, IndexError, AssertionError, ZeroDivisionError,
                 RuntimeError)


def model_from_folder(checkpoint, family: str, load_class, *, check=None, hub=None, around=None,
                      max_parameters: int | None = None) -> torch.nn.Module:
    """``cls(**config)`` with the folder's safetensors weights, checked by ``load_weights`` — what a hub mixin's
    ``from_pretrained`` does, without its pickle fallback, with the config checked and the network closed.

    ``checkpoint``: a local folder, or a hub repo (``hub_id``; then only its config and safetensors are
    downloaded — the one network use, and only for a name that says hub). ``load_class()`` gives the model
    class; it is called once the folder has been read and checked, so a bad folder is refused even where the
    model's code is not installed. ``check(config)``: the family's refusals of configs that would fetch code or
    weights, or that are not its architecture, run before anything is built. The build runs in
    ``maskattn.recon.offline.offline`` (no network; hub code only from the checkouts ``hub()`` names), first on
    the meta device when ``max_parameters`` is given, so a config of a model larger than that is refused
    before any memory is allocated; ``around()``: a context entered around the builds (the family's code on
    ``sys.path``). Tied tensors stored once (as ``save_pretrained`` writes them) load.
    """
    import contextlib

    from maskattn.recon.offline import offline

    folder = Path(checkpoint).expanduser() if is_local_path(checkpoint) else hub_snapshot(str(checkpoint), family)
    config, state = read_hub_folder(folder, family)
    if check is not None:
        check(config)
    cls = load_class()
    hub_dirs = hub() if callable(hub) else hub
    around = around or contextlib.nullcontext

    def build(**where):
        import copy

        try:
            with around(), offline(f"{family} from {folder}", hub_dirs):
                if where:
                    with torch.device("meta"):
                        return cls(**copy.deepcopy(config))
                return cls(**copy.deepcopy(config))
        except MaskAttnError:
            raise
        except _BUILD_ERRORS as err:
            raise MaskAttnError(f"a {family} config.json of {cls.__name__}'s constructor arguments",
                                got=f"{folder / 'config.json'}: {_first_line(err)}",
                                fix="download the folder again") from err

    if max_parameters is not None:
        n = sum(p.numel() for p in build(meta=True).parameters())
        if n > max_parameters:
            raise MaskAttnError(f"a {family} config.json of a model of at most {max_parameters:,} parameters",
                                got=f"{n:,} parameters in {folder / 'config.json'}",
                                fix="download the folder again (its config is not a released one)")
    model = build()
    return load_weights(model, state, family=family, path=folder)
