"""Mask I/O for SAM2 / SAM3 outputs: readers into ``InstanceMasks``, writers out of it, and the D_t export.

Formats:

- DAVIS palette PNGs, one per frame (``<frame>.png``, pixel = track id, 0 = background), as SAM2's
  ``vos_inference.py`` writes them (where masks overlap, the lower id wins);
- per-object folders ``<track>/<frame>.png`` with 0/1 or 0/255;
- SAM3 propagation outputs saved per frame: ``<frame>.npz`` or ``<frame>.safetensors`` holding
  ``out_obj_ids`` (N,) and ``out_binary_masks`` (N, H, W);
- COCO RLE JSON in YouTube-VIS style (one RLE or null per frame per track), via pycocotools;
- D_t out as 0/255 PNG per frame (the paper's export) and as one safetensors stack.

Every reader names the file and frame in its ``MaskAttnError``; every writer is atomic. Per-frame files
are indexed by the number their names end in (``maskattn.frameindex``, never by name order); DAVIS
and SAM3 folders hold one file per frame, so they must be numbered 0, 1, … without gaps (a missing
file would otherwise read as a frame without hands).

Example::

    >>> import numpy as np, tempfile, pathlib
    >>> inst = InstanceMasks({0: {1: np.eye(4, dtype=bool)}}, names={1: "hand"})
    >>> d = pathlib.Path(tempfile.mkdtemp()) / "davis"
    >>> write_davis(inst, d)
    >>> np.array_equal(read_davis(d).get(0, 1), np.eye(4, dtype=bool))
    True
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from maskattn.atomic import atomic_dir, atomic_path
from maskattn.errors import MaskAttnError
from maskattn.frameindex import contiguous, numbered
from maskattn.prior.instances import InstanceMasks

__all__ = ["read_davis", "write_davis", "read_object_folders", "write_object_folders", "read_sam3", "write_sam3",
           "read_coco_rle", "write_coco_rle", "write_prior_pngs", "read_prior_pngs", "write_prior_safetensors",
           "read_prior_safetensors", "prior_png_numbers", "read_instances"]


def _pil():
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - Pillow is in the io extra
        raise MaskAttnError("Pillow for PNG masks", got="not installed", fix="pip install 'maskattn[io]'") from err
    return Image


def _per_frame(folder: Path, patterns, what: str, start: int | None = 0) -> list[tuple[Path, int]]:
    """The visible files of ``folder`` matching ``patterns`` as (path, frame number), numbered without gaps."""
    files = [f for pat in patterns for f in folder.glob(pat) if not f.name.startswith(".")]
    return contiguous(numbered(files), f"{what} in {folder}", start=start)


def _open_png(path: Path):
    Image = _pil()
    try:
        img = Image.open(path)
        img.load()
    except Exception as err:
        raise MaskAttnError("a readable PNG", got=f"{path}: {err}") from err
    return img


def _palette() -> list[int]:
    """The DAVIS palette: the PASCAL VOC bit-interleaved colour map."""
    pal = []
    for i in range(256):
        r = g = b = 0
        c = i
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        pal += [r, g, b]
    return pal


def read_davis(folder, names: dict | None = None) -> InstanceMasks:
    """Palette PNGs ``<frame>.png`` (pixel = track id) → InstanceMasks."""
    folder = Path(folder)
    files = _per_frame(folder, ["*.png"], "DAVIS palette PNGs")
    if not files:
        raise MaskAttnError("a folder of DAVIS palette PNGs", got=f"no .png in {folder}")
    masks = {}
    for f, t in files:
        img = _open_png(f)
        if img.mode != "P":
            raise MaskAttnError("a palette (mode P) PNG with track ids as pixel values", got=f"{f} in mode {img.mode}",
                                fix="for one 0/255 mask per object use read_object_folders")
        labels = np.asarray(img)
        masks[t] = {int(i): labels == i for i in np.unique(labels) if i != 0}
    return InstanceMasks(masks, names=names or {})


def write_davis(inst: InstanceMasks, folder, overwrite: bool = False, num_digits: int = 5) -> None:
    """InstanceMasks → palette PNGs; where masks overlap, the lower track id wins (as SAM2 writes them)."""
    Image = _pil()
    if max(inst.track_ids, default=0) > 255:
        raise MaskAttnError("track ids ≤ 255 for palette PNGs", got=f"id {max(inst.track_ids)}",
                            fix="use write_object_folders or write_coco_rle")
    palette = _palette()
    with atomic_dir(folder, overwrite) as tmp:
        for t in range(inst.num_frames):
            labels = np.zeros(inst.size, np.uint8)
            for tid in sorted(inst.masks.get(t, {}), reverse=True):
                labels[inst.masks[t][tid]] = tid
            img = Image.fromarray(labels, mode="P")
            img.putpalette(palette)
            img.save(tmp / f"{t:0{num_digits}d}.png")


def _binary_png(path: Path) -> np.ndarray:
    img = _open_png(path)
    arr = np.asarray(img.convert("L") if img.mode not in ("L", "1", "P") else img)
    values = set(np.unique(arr).tolist())
    if not values <= {0, 1, 255} or values >= {1, 255}:
        raise MaskAttnError("a binary PNG with values 0/1 or 0/255", got=f"{path} with values {sorted(values)[:6]}")
    return arr != 0


def read_object_folders(folder, names: dict | None = None) -> InstanceMasks:
    """``<track>/<frame>.png`` binary masks → InstanceMasks (folder names are the track ids)."""
    folder = Path(folder)
    tracks = sorted(p for p in folder.iterdir() if p.is_dir())
    if not tracks:
        raise MaskAttnError("one sub-folder per track id", got=f"none in {folder}")
    masks: dict = {}
    for d in tracks:
        if not d.name.isdigit():
            raise MaskAttnError("track folders named by their integer id", got=str(d))
        for f, t in numbered(f for f in d.glob("*.png") if not f.name.startswith(".")):
            masks.setdefault(t, {})[int(d.name)] = _binary_png(f)
    return InstanceMasks(masks, names=names or {})


def write_object_folders(inst: InstanceMasks, folder, overwrite: bool = False, num_digits: int = 5) -> None:
    """InstanceMasks → ``<track:03d>/<frame>.png`` with 0/255 values."""
    Image = _pil()
    with atomic_dir(folder, overwrite) as tmp:
        for t, tracks in inst.masks.items():
            for tid, m in tracks.items():
                d = tmp / f"{tid:03d}"
                d.mkdir(exist_ok=True)
                Image.fromarray(m.astype(np.uint8) * 255).save(d / f"{t:0{num_digits}d}.png")


def read_sam3(folder, names: dict | None = None) -> InstanceMasks:
    """SAM3 per-frame outputs (``<frame>.npz`` / ``.safetensors`` with out_obj_ids, out_binary_masks) → InstanceMasks.

    Only those two arrays are read: an ``np.savez(f, **outputs)`` of SAM3's ``outputs`` also holds
    ``out_probs``, ``out_boxes_xywh`` and ``frame_stats`` (``None`` or a dict, stored as a pickled object
    array, which is never unpickled here). A frame where SAM3 found nothing has ``out_binary_masks`` of
    shape (0, H, W); the frame size is taken from it, so a video without any instance still reads.
    """
    folder = Path(folder)
    files = _per_frame(folder, ["*.npz", "*.safetensors"], "SAM3 outputs")
    if not files:
        raise MaskAttnError("per-frame SAM3 outputs as .npz or .safetensors", got=f"none in {folder}")
    masks, size = {}, None
    keys = ("out_obj_ids", "out_binary_masks")
    for f, t in files:
        try:
            if f.suffix == ".npz":
                with np.load(f, allow_pickle=False) as z:
                    data = {k: z[k] for k in keys if k in z.files}
                    present = z.files
            else:
                from safetensors import safe_open

                with safe_open(str(f), framework="numpy") as z:
                    present = list(z.keys())
                    data = {k: z.get_tensor(k) for k in keys if k in present}
        except Exception as err:
            raise MaskAttnError("a readable SAM3 output file", got=f"{f}: {err}") from err
        if len(data) != 2:
            raise MaskAttnError("arrays out_obj_ids and out_binary_masks", got=f"{f} with {sorted(present)}")
        ids, bm = np.asarray(data["out_obj_ids"]).reshape(-1), np.asarray(data["out_binary_masks"])
        if bm.ndim != 3 or bm.shape[0] != ids.shape[0]:
            raise MaskAttnError("out_binary_masks (N, H, W) for N ids", got=f"{f}: ids {ids.shape}, masks {bm.shape}")
        if size is None:
            size = tuple(bm.shape[1:])
        elif tuple(bm.shape[1:]) != size:
            raise MaskAttnError(f"SAM3 outputs of one frame size {size}", got=f"{tuple(bm.shape[1:])} in {f}")
        masks[t] = {int(i): m for i, m in zip(ids, bm)}
    return InstanceMasks(masks, names=names or {}, num_frames=len(files), size=size)


def write_sam3(inst: InstanceMasks, folder, overwrite: bool = False) -> None:
    """InstanceMasks → SAM3-style ``<frame>.npz`` files."""
    with atomic_dir(folder, overwrite) as tmp:
        for t in range(inst.num_frames):
            tracks = inst.masks.get(t, {})
            ids = np.array(sorted(tracks), np.int64)
            bm = np.stack([tracks[i] for i in ids]) if len(ids) else np.zeros((0,) + inst.size, bool)
            np.savez_compressed(tmp / f"{t:05d}.npz", out_obj_ids=ids, out_binary_masks=bm)


def _mask_api():
    try:
        from pycocotools import mask as mask_utils
    except ImportError as err:  # pragma: no cover
        raise MaskAttnError("pycocotools for COCO RLE", got="not installed", fix="pip install 'maskattn[io]'") from err
    return mask_utils


def read_coco_rle(path) -> InstanceMasks:
    """YouTube-VIS-style JSON (``{"annotations": [{id, category_id, segmentations: [rle|null, …]}], "categories"}``
    or a bare list of such records) → InstanceMasks with names from the categories."""
    mask_utils = _mask_api()
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except Exception as err:
        raise MaskAttnError("a readable JSON file", got=f"{path}: {err}") from err
    expected = '{"annotations": [{id, category_id, segmentations: [rle | null, …]}], "categories": […]}'
    if isinstance(data, dict):
        if "annotations" not in data:
            raise MaskAttnError(f"COCO / YouTube-VIS JSON {expected}", got=f"{path} with keys {sorted(data)[:6]}")
        records, cats = data["annotations"], data.get("categories", [])
    else:
        records, cats = data, []
    if not isinstance(records, list) or not isinstance(cats, list):
        raise MaskAttnError(f"COCO / YouTube-VIS JSON {expected}", got=f"{path}: annotations / categories not lists")
    categories = {}
    for c in cats:
        if not isinstance(c, dict) or not isinstance(c.get("id"), int) or not isinstance(c.get("name"), str):
            raise MaskAttnError("categories {id: int, name: str}", got=f"{path}: {c!r}"[:120])
        categories[c["id"]] = c["name"]
    masks, names = {}, {}
    for k, rec in enumerate(records):
        if not isinstance(rec, dict) or "segmentations" not in rec:
            raise MaskAttnError("records with 'segmentations'", got=f"{path}: record {k} is {str(rec)[:60]}")
        if not isinstance(rec["segmentations"], list):
            raise MaskAttnError("'segmentations' as a list (one RLE or null per frame)",
                                got=f"{path}: record {k} has {type(rec['segmentations']).__name__}")
        tid = rec.get("id", k + 1)
        if isinstance(tid, bool) or not isinstance(tid, int) or tid < 0:
            raise MaskAttnError("integer track ids ('id')", got=f"{path}: record {k} with id {tid!r}")
        cat = rec.get("category_id")
        if cat is not None and (isinstance(cat, bool) or not isinstance(cat, int)):
            raise MaskAttnError("an integer category_id (or none)", got=f"{path}: track {tid} with category_id {cat!r}")
        if categories and cat not in categories:
            raise MaskAttnError("a category for every track", got=f"{path}: track {tid} with category_id {cat!r}")
        if cat in categories:
            names[tid] = categories[cat]
        for t, rle in enumerate(rec["segmentations"]):
            if rle is None:
                continue
            if not isinstance(rle, dict):
                raise MaskAttnError("valid COCO RLE {size, counts} or null", got=f"{path}: track {tid}, frame {t}: {rle!r}"[:120])
            try:
                counts = rle["counts"]
                m = mask_utils.decode({"size": rle["size"], "counts": counts.encode() if isinstance(counts, str) else counts})
            except Exception as err:
                raise MaskAttnError("valid COCO RLE", got=f"{path}: track {tid}, frame {t}: {err}") from err
            masks.setdefault(t, {})[tid] = m.astype(bool)
    return InstanceMasks(masks, names=names, num_frames=max(len(r["segmentations"]) for r in records) if records else None)


def write_coco_rle(inst: InstanceMasks, path) -> None:
    """InstanceMasks → YouTube-VIS-style JSON with one RLE (or null) per frame per track."""
    mask_utils = _mask_api()
    cat_ids = {name: k + 1 for k, name in enumerate(sorted(set(inst.names.values())))}
    annotations = []
    for tid in inst.track_ids:
        segs = []
        for t in range(inst.num_frames):
            m = inst.get(t, tid)
            if m is None:
                segs.append(None)
            else:
                rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
                segs.append({"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode()})
        annotations.append({"id": tid, "video_id": 1, "category_id": cat_ids.get(inst.names.get(tid)), "segmentations": segs})
    payload = {"annotations": annotations, "categories": [{"id": i, "name": n} for n, i in cat_ids.items()]}
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload))


def write_prior_pngs(D: np.ndarray, folder, overwrite: bool = False, num_digits: int = 5, marker: str | None = None) -> None:
    """D (T, H, W) bool → ``<frame>.png`` with strict 0/255 values (the paper's export); ``marker``: the writer
    recorded in the folder (``maskattn.atomic.atomic_dir``)."""
    Image = _pil()
    D = np.asarray(D)
    if D.ndim != 3 or D.dtype != bool:
        raise MaskAttnError("a bool prior of shape (T, H, W)", got=f"{D.dtype} {D.shape}")
    with atomic_dir(folder, overwrite, marker=marker) as tmp:
        for t, m in enumerate(D):
            Image.fromarray(m.astype(np.uint8) * 255).save(tmp / f"{t:0{num_digits}d}.png")


def read_prior_pngs(folder) -> np.ndarray:
    """0/255 (or 0/1) PNG per frame → bool (T, H, W), frames in numeric order (no gaps); sizes must agree.

    ``prior_png_numbers(folder)`` gives the frame numbers the files name, to pair them with the frames.
    """
    files = prior_png_numbers(folder, paths=True)
    if not files:
        raise MaskAttnError("a folder of binary mask PNGs", got=f"none in {folder}")
    frames = [_binary_png(f) for f, _ in files]
    sizes = {m.shape for m in frames}
    if len(sizes) > 1:
        raise MaskAttnError("mask PNGs of one size", got=f"sizes {sorted(sizes)} in {folder}")
    return np.stack(frames)


def prior_png_numbers(folder, paths: bool = False):
    """The frame numbers a folder of mask PNGs names, in order (numbered without gaps, any first number)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MaskAttnError("a folder of binary mask PNGs or a .safetensors stack", got=str(folder))
    pairs = _per_frame(folder, ["*.png"], "mask PNGs", start=None)
    return pairs if paths else [n for _, n in pairs]


def write_prior_safetensors(D: np.ndarray, path, key: str = "dynamic") -> None:
    """D (T, H, W) bool → one safetensors file (uint8 0/1 under ``key``)."""
    from safetensors.numpy import save_file

    with atomic_path(path) as tmp:
        save_file({key: np.ascontiguousarray(np.asarray(D, bool).astype(np.uint8))}, str(tmp))


def read_prior_safetensors(path, key: str = "dynamic") -> np.ndarray:
    from safetensors.numpy import load_file

    try:
        return load_file(str(path))[key].astype(bool)
    except Exception as err:
        raise MaskAttnError(f"a safetensors file with a {key!r} array", got=f"{path}: {err}") from err


def read_instances(path, names: dict | None = None) -> InstanceMasks:
    """Any supported instance format, recognised from what ``path`` holds."""
    path = Path(path)
    if not path.exists():
        raise MaskAttnError("an existing instance-mask file or folder", got=str(path))
    if path.is_file():
        if path.suffix == ".json":
            inst = read_coco_rle(path)
            if names:
                inst.names.update(names)
            return inst
        raise MaskAttnError("a COCO RLE .json file or a folder", got=str(path))
    if any(path.glob("*.npz")) or any(path.glob("*.safetensors")):
        return read_sam3(path, names)
    if any(p.is_dir() for p in path.iterdir()):
        return read_object_folders(path, names)
    return read_davis(path, names)
