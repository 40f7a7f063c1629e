"""``maskattn segment`` writes each frame's masks as it goes and a rerun continues an interrupted run.

While it runs, ``--out``'s sibling ``.<out>.segment-resume/`` holds

- ``manifest.json`` — the run's settings (model, config, input size, checkpoint digest, seed, precision,
  device type, the prompts and the digest of the staged frames); a rerun with other settings is refused
  (continue it with the same ones, or pass ``--overwrite`` to start afresh);
- ``frames/<t:05d>.npz`` — each frame's masks (``out_obj_ids``, ``out_binary_masks``), written atomically;
- ``state.safetensors`` + ``state.json`` — every ``EVERY`` frames a checkpoint of the tracker's memory: the
  outputs SAM2 keeps per object for the frames it still attends to (the last ``window`` frames of the
  pass, and the first ones after the prompts, which the backward pass attends to), where the pass is, and
  the frames done. A rerun restores them and propagates on from there: its frames are those an
  uninterrupted run gives (``tests/test_segment_resume.py``). Frames written after the last checkpoint are
  computed again.

The folder is locked while a run writes it (``maskattn.recon.runlock``); when the run is done, ``--out`` is
written in one atomic step and the folder goes. A run that stopped before its first frame leaves nothing.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

from maskattn.atomic import atomic_path
from maskattn.errors import MaskAttnError

__all__ = ["Staging", "staging_path", "frames_digest", "pack", "EVERY"]

EVERY = 16  # frames between two checkpoints of the tracker's memory
MARKER = "maskattn segment (resumable, unfinished)"


def pack(tensor):
    """A CPU copy of ``tensor`` with its own contiguous storage, as safetensors saves it and as it loads back.

    SAM2 keeps views among its memory (``maskmem_pos_enc`` is an ``expand`` of one cached tensor, stride 0 on the
    batch axis); ``.clone()`` keeps such strides and safetensors refuses them, so every tensor is packed here.

    >>> import torch
    >>> v = torch.arange(3.).reshape(1, 3).expand(2, 3)
    >>> v.is_contiguous(), pack(v).is_contiguous(), torch.equal(pack(v), v)
    (False, True, True)
    """
    import torch

    return tensor.detach().to("cpu").clone(memory_format=torch.contiguous_format).contiguous()


def staging_path(out) -> Path:
    out = Path(out)
    return out.with_name(f".{out.name}.segment-resume")


def frames_digest(folder) -> str:
    """SHA-256 over the names and bytes of the staged JPEG frames (what the predictor reads)."""
    h = hashlib.sha256()
    for p in sorted(Path(folder).glob("*.jpg")):
        h.update(p.name.encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


class Staging:
    """The resume folder of one ``--out`` for one set of ``settings`` (a JSON-able dict)."""

    def __init__(self, out, settings: dict):
        self.out = Path(out)
        self.dir = staging_path(out)
        self.settings = json.loads(json.dumps(settings, sort_keys=True))

    # -------------------------------------------------------------- opening
    def open(self, overwrite: bool = False) -> bool:
        """Make or check the folder; True when it holds an interrupted run to continue. Refuses other settings."""
        if overwrite and self.dir.exists():
            shutil.rmtree(self.dir)
        manifest = self.dir / "manifest.json"
        if manifest.is_file():
            try:
                had = json.loads(manifest.read_text())["settings"]
            except (ValueError, KeyError, TypeError) as err:
                raise MaskAttnError(f"a readable {manifest}", got=f"{err!r}",
                                    fix=f"pass --overwrite to start afresh (it removes {self.dir})") from err
            changed = sorted(k for k in set(had) | set(self.settings) if had.get(k) != self.settings.get(k))
            if changed:
                raise MaskAttnError(f"the settings of the interrupted `maskattn segment` into {self.out} (kept in {self.dir})",
                                    got=f"other {', '.join(changed)} than that run's",
                                    fix=f"rerun it with the same inputs and options to continue it, or pass --overwrite "
                                        f"to start afresh (it removes {self.dir})")
            return (self.dir / "state.json").is_file()
        (self.dir / "frames").mkdir(parents=True, exist_ok=True)
        with atomic_path(manifest) as tmp:
            tmp.write_text(json.dumps({"marker": MARKER, "settings": self.settings}, indent=1))
        return False

    # -------------------------------------------------------------- frames
    def write_frame(self, t: int, masks: dict, size) -> None:
        ids = np.array(sorted(masks), np.int64)
        bm = np.stack([np.asarray(masks[i], bool) for i in ids]) if len(ids) else np.zeros((0, *size), bool)
        with atomic_path(self.dir / "frames" / f"{t:05d}.npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, out_obj_ids=ids, out_binary_masks=bm)

    def read_frames(self, frames) -> dict:
        out = {}
        for t in frames:
            with np.load(self.dir / "frames" / f"{t:05d}.npz") as z:
                out[int(t)] = {int(i): m for i, m in zip(z["out_obj_ids"], z["out_binary_masks"])}
        return out

    # -------------------------------------------------------------- checkpoints
    def checkpoint(self, tensors: dict, meta: dict) -> None:
        """Save the tracker's memory ``tensors`` ({name: torch tensor}) and ``meta`` (JSON), state.json last."""
        from safetensors.torch import save_file

        packed = {k: pack(v) for k, v in tensors.items()}
        with atomic_path(self.dir / "state.safetensors") as tmp:
            save_file(packed, str(tmp))
        digest = hashlib.sha256((self.dir / "state.safetensors").read_bytes()).hexdigest()
        with atomic_path(self.dir / "state.json") as tmp:
            tmp.write_text(json.dumps({**meta, "state_sha256": digest}, indent=1))

    def read_checkpoint(self):
        """``(meta, tensors)`` of the last checkpoint, or None; a state file that is not the recorded one is refused."""
        from safetensors.torch import load_file

        if not (self.dir / "state.json").is_file():
            return None
        meta = json.loads((self.dir / "state.json").read_text())
        state = self.dir / "state.safetensors"
        if not state.is_file() or hashlib.sha256(state.read_bytes()).hexdigest() != meta.get("state_sha256"):
            raise MaskAttnError(f"the checkpoint {state} that {self.dir / 'state.json'} records",
                                got="a missing or different file", fix="pass --overwrite to start afresh")
        return meta, load_file(str(state))

    def finish(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    def holds_frames(self) -> bool:
        return (self.dir / "frames").is_dir() and any((self.dir / "frames").glob("*.npz"))
