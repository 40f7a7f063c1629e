"""Issue 26 (item 5): frames are read as every family's loader reads them — ``Image.open(f).convert("RGB")`` — and
refused where the loaders would disagree: an RGBA PNG with transparent pixels (VGGT composites on white, π³, DA3
and MapAnything drop the alpha) and a JPEG with an EXIF rotation (MapAnything's ``exif_transpose`` applies it, the
other three do not). Twins: the same files made agreeable (opaque alpha, orientation 1) read as every loader reads
them, including DA3's real ``InputProcessor`` on the file paths."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from maskattn.errors import MaskAttnError
from maskattn.recon.plan.frames import FrameSource

FAMILIES = ("vggt", "pi3", "da3", "mapanything")


def _vggt_read(path):  # load_and_preprocess_images' read (vggt/utils/load_fn.py)
    img = Image.open(path)
    if img.mode == "RGBA":
        background = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(background, img)
    return np.array(img.convert("RGB"))


def _drop_read(path):  # π³'s load_images_as_tensor and DA3's InputProcessor: Image.open(p).convert("RGB")
    return np.array(Image.open(path).convert("RGB"))


def _mapanything_read(path):  # load_images: exif_transpose(Image.open(p)).convert("RGB")
    from PIL.ImageOps import exif_transpose

    return np.array(exif_transpose(Image.open(path)).convert("RGB"))


LOADERS = {"vggt": _vggt_read, "pi3": _drop_read, "da3": _drop_read, "mapanything": _mapanything_read}


def _rgba(folder, opaque: bool):
    rng = np.random.default_rng(0)
    px = rng.integers(0, 256, (12, 16, 4), dtype=np.uint8)
    px[..., 3] = 255
    if not opaque:
        px[::2, :, 3] = 0  # half the rows transparent
    folder.mkdir()
    Image.fromarray(px, "RGBA").save(folder / "0.png")
    return folder


def _exif_jpeg(folder, orientation: int):
    px = np.random.default_rng(1).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    exif = Image.Exif()
    exif[0x0112] = orientation
    folder.mkdir()
    Image.fromarray(px).save(folder / "0.jpg", exif=exif.tobytes(), quality=95)
    return folder


@pytest.mark.parametrize("family", FAMILIES)
def test_a_transparent_rgba_png_is_refused_where_the_loaders_disagree(tmp_path, family):
    d = _rgba(tmp_path / "f", opaque=False)
    reads = {f: LOADERS[f](d / "0.png") for f in FAMILIES}
    assert not np.array_equal(reads["vggt"], reads[family]) or family == "vggt"  # the disagreement is real
    assert not all(np.array_equal(reads["vggt"], reads[f]) for f in FAMILIES)
    with pytest.raises(MaskAttnError, match=r"transparent pixels .* 96 of 192 pixels with alpha < 255 in 0\.png"):
        FrameSource(d)


@pytest.mark.parametrize("family", FAMILIES)
def test_an_opaque_rgba_png_reads_as_each_loader(tmp_path, family):  # twin
    d = _rgba(tmp_path / "f", opaque=True)
    assert np.array_equal(FrameSource(d)[0], LOADERS[family](d / "0.png"))


@pytest.mark.parametrize("family", FAMILIES)
def test_an_exif_rotated_jpeg_is_refused_where_the_loaders_disagree(tmp_path, family):
    d = _exif_jpeg(tmp_path / "f", orientation=6)  # 90° clockwise: H and W swap under exif_transpose
    reads = {f: LOADERS[f](d / "0.jpg") for f in FAMILIES}
    assert reads["mapanything"].shape[:2] == (16, 12) and reads["pi3"].shape[:2] == (12, 16)
    assert reads[family].shape[:2] == ((16, 12) if family == "mapanything" else (12, 16))
    with pytest.raises(MaskAttnError, match=r"EXIF rotation .*; got EXIF orientation 6 in 0\.jpg"):
        FrameSource(d)


@pytest.mark.parametrize("family", FAMILIES)
def test_a_jpeg_with_orientation_1_reads_as_each_loader(tmp_path, family):  # twin
    d = _exif_jpeg(tmp_path / "f", orientation=1)
    assert np.array_equal(FrameSource(d)[0], LOADERS[family](d / "0.jpg"))


def test_frames_from_files_are_what_da3s_input_processor_reads(tmp_path):
    pytest.importorskip("imageio")  # InputProcessor's module imports it
    pytest.importorskip("depth_anything_3")
    import torch
    from depth_anything_3.utils.io.input_processor import InputProcessor

    from maskattn.models.da3 import DA3Reconstructor

    d = _exif_jpeg(tmp_path / "f", orientation=1)
    Image.fromarray(np.random.default_rng(2).integers(0, 256, (12, 16, 3), dtype=np.uint8)).save(d / "1.jpg")
    src = FrameSource(d)
    ours = DA3Reconstructor(None, process_res=28).inputs(src.stack([0, 1]))
    theirs, _, _ = InputProcessor()([str(d / "0.jpg"), str(d / "1.jpg")], process_res=28, num_workers=1, sequential=True)
    assert ours.stride() == theirs[None].stride() and torch.equal(ours, theirs[None])
