"""The synthetic sequence on disk, in the formats the rest of maskattn reads (what ``maskattn synth`` writes).

Layout of the folder::

    frames/00000.png …         RGB frames
    instances/00000.png …      DAVIS palette PNGs (pixel = track id)
    names.json                 {track_id: name}
    hands.json                 [hand track ids]
    onsets.json                {object_id: [[start, end], …]} (inclusive windows)
    trajectory_gt.txt          TUM (timestamp tx ty tz qx qy qz qw), cam2world, OpenCV
    intrinsics.json            {"K": 3×3, "height": H, "width": W, "fps": fps}
    depth.safetensors          "depth" (T, H, W) float32 z-depth, "static" (T, H, W) uint8

Example::

    >>> import tempfile, pathlib
    >>> from maskattn.testing import synthetic_sequence
    >>> d = pathlib.Path(tempfile.mkdtemp()) / "synth"
    >>> write_synthetic(synthetic_sequence(4, (16, 24)), d)
    >>> read_synthetic(d).rgb.shape
    (4, 16, 24, 3)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from maskattn.atomic import atomic_dir
from maskattn.errors import MaskAttnError

__all__ = ["write_synthetic", "read_synthetic"]


def write_synthetic(seq, folder, overwrite: bool = False) -> None:
    from PIL import Image
    from safetensors.numpy import save_file

    from maskattn.prior.instances import InstanceMasks
    from maskattn.prior.io import write_davis
    from maskattn.recon.export import write_tum

    with atomic_dir(folder, overwrite) as tmp:
        (tmp / "frames").mkdir()
        for t, img in enumerate(seq.rgb):
            Image.fromarray(img).save(tmp / "frames" / f"{t:05d}.png")
        write_davis(InstanceMasks(seq.instances, names=seq.names, num_frames=seq.num_frames, size=seq.rgb.shape[1:3]),
                    tmp / "instances")
        (tmp / "names.json").write_text(json.dumps({str(k): v for k, v in seq.names.items()}, indent=1))
        (tmp / "hands.json").write_text(json.dumps(sorted(seq.hands)))
        (tmp / "onsets.json").write_text(json.dumps({str(k): [list(w) for w in v] for k, v in seq.windows.items()}, indent=1))
        write_tum(tmp / "trajectory_gt.txt", seq.cam2world, np.arange(seq.num_frames) / seq.fps)
        H, W = seq.rgb.shape[1:3]
        (tmp / "intrinsics.json").write_text(json.dumps({"K": seq.intrinsics.tolist(), "height": H, "width": W,
                                                         "fps": seq.fps, "motion": seq.motion, "segments": seq.segments}))
        save_file({"depth": np.ascontiguousarray(seq.depth), "static": seq.static.astype(np.uint8)},
                  str(tmp / "depth.safetensors"))


def read_synthetic(folder):
    """Load a folder written by ``write_synthetic`` back into a ``SyntheticSequence``."""
    from safetensors.numpy import load_file

    from maskattn.prior.io import read_davis
    from maskattn.recon.export import read_tum
    from maskattn.recon.frames import FrameSource
    from maskattn.testing.synthetic import SyntheticSequence

    folder = Path(folder)
    if not (folder / "depth.safetensors").exists():
        raise MaskAttnError("a folder written by `maskattn synth` (with depth.safetensors)", got=str(folder))
    meta = json.loads((folder / "intrinsics.json").read_text())
    src = FrameSource(folder / "frames")
    rgb = src.stack(range(len(src)))
    d = load_file(str(folder / "depth.safetensors"))
    inst = read_davis(folder / "instances")
    _, cam2world = read_tum(folder / "trajectory_gt.txt")
    counts = {"frames": len(rgb), "depth maps": len(d["depth"]), "ground-truth poses": len(cam2world)}
    if len(set(counts.values())) > 1 or src.numbers[0] != 0:
        raise MaskAttnError("a synth folder with one frame, depth map and pose per frame, frames numbered from 0",
                            got=", ".join(f"{v} {k}" for k, v in counts.items()) + f" (first frame {src.numbers[0]})",
                            fix="rewrite the folder with `maskattn synth --overwrite`; RGB would be misaligned "
                                "against depth and poses")
    names = {int(k): v for k, v in json.loads((folder / "names.json").read_text()).items()}
    windows = {int(k): [tuple(w) for w in v] for k, v in json.loads((folder / "onsets.json").read_text()).items()}
    instances = {t: inst.masks.get(t, {}) for t in range(len(rgb))}
    return SyntheticSequence(rgb, d["depth"], cam2world, np.asarray(meta["K"]), instances,
                             set(json.loads((folder / "hands.json").read_text())), names, windows,
                             d["static"].astype(bool), meta["fps"], meta.get("motion", "mixed"),
                             {k: tuple(v) for k, v in meta.get("segments", {}).items()})
