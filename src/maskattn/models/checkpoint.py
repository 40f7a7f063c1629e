"""Weights files of ``LearnedReconstructor``: safetensors with the architecture and the training record in its metadata.

``save_learned`` writes atomically (a half-written file never replaces a good one); ``load_learned``
reads through the project's checked loader (``maskattn.recon.weights``: tensors only, every key and
shape checked before anything is copied) and rebuilds the network from the file's own config.
``load_learned()`` with no path loads the shipped weights (``SHIPPED``).

Example::

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "w.safetensors"
    >>> save_learned(LearnedReconstructor(LearnedConfig(dim=32, depth=2, head_layers=(1,))), p, {"steps": 0})
    >>> model, record = load_learned(p)
    >>> model.config.dim, record["steps"]
    (32, 0)
"""

from __future__ import annotations

import json
from pathlib import Path

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError
from maskattn.models.learned import LearnedConfig, LearnedReconstructor

__all__ = ["SHIPPED", "save_learned", "load_learned", "read_record"]

SHIPPED = Path(__file__).parent / "weights" / "learned-v2.safetensors"
FAMILY = "learned"


def save_learned(model: LearnedReconstructor, path, record: dict | None = None) -> None:
    """Write ``model``'s weights, its config and ``record`` (JSON-able: how it was trained) to ``path``."""
    from safetensors.torch import save_file

    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    meta = {"format": "maskattn-learned-v1", "config": json.dumps(model.config.as_dict(), sort_keys=True),
            "record": json.dumps(record or {}, sort_keys=True)}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=meta)


def read_record(path) -> tuple[LearnedConfig, dict]:
    """(config, training record) from a weights file's metadata (JSON only; nothing runs)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise MaskAttnError("a LearnedReconstructor weights file", got=f"{path}: no such file",
                            fix="pass --checkpoint FILE written by `python -m maskattn.models.train`")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        config = LearnedConfig.from_dict(json.loads(meta["config"]))
        record = json.loads(meta.get("record", "{}"))
    except MaskAttnError as err:  # a config that is not this network's: refused as it is, naming the file
        raise MaskAttnError(err.expected, got=f"{path.name}: {err.got}", fix=err.fix) from err
    except (KeyError, ValueError, TypeError, OSError, Exception) as err:  # safetensors raises its own errors
        raise MaskAttnError("a weights file written by `python -m maskattn.models.train` (config in its metadata)",
                            got=f"{path.name}: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
                            fix="retrain with `python -m maskattn.models.train --out FILE`") from err
    return config, record


def load_learned(path=None) -> tuple[LearnedReconstructor, dict]:
    """(model in eval mode, training record) from ``path`` (default: the shipped weights)."""
    from maskattn.recon.weights import load_weights, read_weights

    path = SHIPPED if path is None else Path(path)
    from maskattn.recon.offline import offline

    config, record = read_record(path)  # the config checked (types, ranges, size) before anything is built
    with offline("the learned network"):
        model = LearnedReconstructor(config)
    load_weights(model, read_weights(path, FAMILY), family=FAMILY, path=path,
                 fix="pass weights written by `python -m maskattn.models.train` for this version")
    return model.eval(), record
