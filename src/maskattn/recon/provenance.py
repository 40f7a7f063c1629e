"""What made a saved chunk, so a rerun reuses it only when everything that shaped it is the same.

Every chunk file records its provenance: the reconstructor's identity (its name, class, checkpoint,
``heads`` and parameters — whatever ``reconstructor.provenance()`` or its plain attributes expose), the
variant and its suppression, the chunk's frame indices, and a SHA-256 digest of its frames' pixels and
of its mask slices. ``compare`` says which of them differ; resume reuses a chunk only when none does.

Example::

    >>> import numpy as np
    >>> class Recon:
    ...     name, is_network = "toy", False
    ...     def __init__(self, noise): self.noise = noise
    >>> imgs, idx = np.zeros((2, 4, 4, 3), np.uint8), np.array([0, 1])
    >>> a = chunk_provenance(Recon(0.5), idx, imgs, None, "none", "none")
    >>> compare(a, chunk_provenance(Recon(0.5), idx, imgs, None, "none", "none"))
    []
    >>> compare(a, chunk_provenance(Recon(0.1), idx, imgs, None, "none", "none"))
    ['reconstructor.params.noise: 0.5 → 0.1']
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from maskattn.recon.device import Placement

__all__ = ["FORMAT", "reconstructor_identity", "chunk_provenance", "compare", "array_digest"]

FORMAT = 1
_SCALARS = (bool, int, float, str, type(None))


def array_digest(*arrays) -> str:
    """SHA-256 over the dtype, shape and bytes of each array (``None`` counts as its own value)."""
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"<none>")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _plain(value):
    """A JSON-able view of a parameter value (arrays → digest), or None when it has none."""
    if isinstance(value, _SCALARS):
        return value
    if isinstance(value, Placement):  # device type and precision; the index does not change results
        return value.identity()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)) and all(isinstance(v, _SCALARS) for v in value):
        return list(value)
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        inner = {k: _plain(v) for k, v in value.items()}
        return inner if all(v is not None or value[k] is None for k, v in inner.items()) else None
    if isinstance(value, np.ndarray):
        return {"sha256": array_digest(value)}
    return None


WEIGHTS_DIGEST_LIMIT = 50_000_000  # parameters: larger models are identified by their checkpoint's digest, class and size


def _object(value) -> dict:
    """What identifies a non-plain attribute: its type, and for a torch module its size and (if small) weights."""
    cls = type(value)
    out = {"type": f"{cls.__module__}.{cls.__qualname__}"}
    tag = getattr(value, "checkpoint_sha256", None)  # set by maskattn.recon.weights.load_weights: the file's digest
    if isinstance(tag, str):
        out["checkpoint_sha256"] = tag
    if hasattr(value, "state_dict") and callable(value.state_dict):
        try:
            state = value.state_dict()
            out["numel"] = int(sum(int(t.numel()) for t in state.values()))
            if out["numel"] <= WEIGHTS_DIGEST_LIMIT:
                out["weights_sha256"] = array_digest(*(_numpy(state[k]) for k in sorted(state)))
        except Exception:  # pragma: no cover - not a torch module after all
            out.pop("numel", None)
    return out


def _numpy(t):
    t = t.detach().cpu()
    try:
        return t.numpy()
    except TypeError:  # bfloat16 and friends: digest the float32 values
        return t.float().numpy()


def reconstructor_identity(reconstructor) -> dict:
    """Name, class, network or not, checkpoint, heads and parameters of a reconstructor.

    A reconstructor may define ``provenance() -> dict`` (what identifies its weights and data). Its
    public attributes are recorded in any case: plain ones (numbers, strings, flags) by value, arrays
    by digest, torch modules by type, size, the SHA-256 of the checkpoint file they were loaded from
    (``maskattn.recon.weights.load_weights`` records it, whatever the size) and — up to 50 M parameters —
    a digest of their weights, anything else by type. A plain function is identified by its qualified name.
    """
    cls = type(reconstructor)
    params = {}
    for key, value in sorted(vars(reconstructor).items()) if hasattr(reconstructor, "__dict__") else ():
        if key.startswith("_"):
            continue
        plain = _plain(value)
        params[key] = plain if plain is not None or value is None else _object(value)
    kind = f"{cls.__module__}.{cls.__qualname__}"
    if hasattr(reconstructor, "__qualname__") and not isinstance(reconstructor, type):  # a function or method
        kind += f":{getattr(reconstructor, '__module__', '')}.{reconstructor.__qualname__}"
    ident = {"name": getattr(reconstructor, "name", "custom"), "class": kind,
             "is_network": bool(getattr(reconstructor, "is_network", True)),
             "checkpoint": getattr(reconstructor, "checkpoint", None), "heads": _plain(getattr(reconstructor, "heads", False)),
             "params": params}
    if hasattr(reconstructor, "provenance"):
        ident["extra"] = reconstructor.provenance()
    return json.loads(json.dumps(ident, sort_keys=True, default=str))


def chunk_provenance(reconstructor, frames, images, masks, suppression: str, variant: str | None,
                     identity: dict | None = None) -> dict:
    """The provenance record of one chunk (``identity`` saves recomputing ``reconstructor_identity``)."""
    return {"format": FORMAT, "reconstructor": identity if identity is not None else reconstructor_identity(reconstructor),
            "variant": variant, "suppression": suppression, "frames": [int(f) for f in frames],
            "images_sha256": array_digest(np.asarray(images)),
            "masks_sha256": array_digest(None if masks is None else np.asarray(masks, bool))}


def frames_digest(per_frame: dict) -> str:
    """One SHA-256 over ``{frame index: that frame's digest}`` in frame order: the frames a run read, as
    ``summary.json``'s ``frames_sha256`` records them (two runs of one video at one stride have the same)."""
    h = hashlib.sha256()
    for k in sorted(per_frame):
        h.update(f"{k}:{per_frame[k]};".encode())
    return h.hexdigest()


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and not set(v) == {"sha256"}:
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _short(v):
    text = json.dumps(v) if not isinstance(v, str) else v
    if isinstance(v, list) and len(v) > 4:
        text = f"[{v[0]}..{v[-1]}] ({len(v)})"
    return text[:12] + "…" if len(text) > 40 else text


def compare(saved: dict | None, wanted: dict) -> list[str]:
    """What differs between a saved provenance and the wanted one, as ``"key: old → new"``; [] = same."""
    if saved is None:
        return ["no provenance recorded (written by an older maskattn)"]
    a, b = _flat(saved), _flat(wanted)
    return [f"{k}: {_short(a.get(k, '<absent>'))} → {_short(b.get(k, '<absent>'))}"
            for k in sorted(set(a) | set(b)) if a.get(k, "<absent>") != b.get(k, "<absent>")]
