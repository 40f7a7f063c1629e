"""A write the OS refuses (disk full, read-only, quota) is a MaskAttnError naming the path and the free space of
its filesystem, exit 2 on the command line, and the previous output stays byte for byte (issue 28, point 6).

The full disk is simulated at the low-level call each writer uses — ``os.replace`` (the atomic rename every
writer ends with), the file write itself, safetensors' save (which reports a full disk as a ``SafetensorError``
wrapping ``IoError``), PIL's PNG save — raising what the OS raises. Each row has its twin: the same command
without the fault does write the file (a new file at the path).
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from maskattn import MaskAttnError
from maskattn.cli.main import main

ENOSPC = OSError(errno.ENOSPC, "No space left on device")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A synth folder, its prior and one run (variant none), made once; each row works on copies."""
    d = tmp_path_factory.mktemp("full")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "12", "--size", "16", "24"]) == 0
    (d / "onsets.json").write_text(json.dumps({"3": [[2, 6]]}))
    assert main(["prior", "--instances", str(d / "s/instances"), "--hands", "hand", "--onsets", str(d / "onsets.json"),
                 "--out", str(d / "p")]) == 0
    assert main(_recon(d, d / "run", "none")) == 0
    return d


def _recon(d, out, variant):
    masks = [] if variant == "none" else ["--masks", str(d / "p/cumulative")]
    return ["reconstruct", "--model", "simulated", "--frames", str(d / "s/frames"), "--chunk", "8", "--overlap", "4",
            "--variant", variant, *masks, "--out", str(out)]


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _replace_fails_for(name):
    """``os.replace`` refusing to move a new output (a ``.part`` temporary) onto ``name``."""
    real = os.replace

    def replace(src, dst, *a, **k):
        if Path(dst).name == name and ".part" in Path(src).name:
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return real(src, dst, *a, **k)
    return replace


def _fault(monkeypatch, kind, name):
    """Make the write of the file called ``name`` fail as a full disk does, at the low-level call ``kind``."""
    if kind == "replace":
        monkeypatch.setattr(os, "replace", _replace_fails_for(name))
    elif kind == "write_bytes":  # the chunk files: their bytes are written in one call
        real = Path.write_bytes
        monkeypatch.setattr(Path, "write_bytes", lambda self, data: (_ for _ in ()).throw(ENOSPC)
                            if name in self.name else real(self, data))
    elif kind == "safetensors":  # trajectory.safetensors, the prior stack
        import safetensors.numpy
        from safetensors import SafetensorError

        real = safetensors.numpy.save_file

        def save_file(tensors, filename, *a, **k):
            if name in Path(filename).name:
                raise SafetensorError("Error while serializing: IoError(Os { code: 28, kind: StorageFull, "
                                      'message: "No space left on device" })')
            return real(tensors, filename, *a, **k)
        monkeypatch.setattr(safetensors.numpy, "save_file", save_file)
    elif kind == "png":  # the prior's PNGs
        from PIL import Image

        real = Image.Image.save
        monkeypatch.setattr(Image.Image, "save", lambda self, fp, *a, **k: (_ for _ in ()).throw(ENOSPC)
                            if name in str(fp) else real(self, fp, *a, **k))


# (row, the low-level call, the file's name, the file whose bytes must survive (relative to the copy), argv)
ROWS = [
    ("chunk file", "write_bytes", "chunk_", "chunks/chunk_000.safetensors", "recon"),
    ("fused.ply", "replace", "fused.ply", "fused.ply", "recon"),
    ("trajectory", "safetensors", "trajectory.safetensors", "trajectory.safetensors", "recon"),
    ("summary.json", "replace", "summary.json", "summary.json", "recon"),
    ("prior PNGs", "png", "cumulative", "p/cumulative/00003.png", "prior"),
    ("prior stack", "safetensors", "cumulative.safetensors", "p/cumulative.safetensors", "prior"),
    ("export glb", "replace", "x.glb", "x.glb", "export"),
    ("export colmap", "replace", "colmap", "colmap/sparse/0/images.txt", "export"),
]


def _setup(made, tmp_path, what):
    """A copy of the made outputs and the argv that rewrites them (with other settings where that matters)."""
    if what == "recon":
        run = _copy(made / "run", tmp_path / "run")
        return run, _recon(made, run, "cumulative") + ["--overwrite"]  # other settings: every chunk and file anew
    if what == "prior":
        _copy(made / "p", tmp_path / "p")
        return tmp_path, ["prior", "--instances", str(made / "s/instances"), "--hands", "hand", "--onsets",
                          str(made / "onsets.json"), "--out", str(tmp_path / "p"), "--overwrite"]
    argv = ["export", str(made / "run"), "--glb", str(tmp_path / "x.glb"), "--colmap", str(tmp_path / "colmap")]
    assert main(argv) == 0
    return tmp_path, [*argv, "--overwrite"]


@pytest.mark.parametrize("row", [r[0] for r in ROWS])
def test_a_full_disk_is_an_error_naming_the_path_and_free_space_and_keeps_the_old_file(made, tmp_path, monkeypatch,
                                                                                        capsys, row):
    _, kind, name, kept, what = next(r for r in ROWS if r[0] == row)
    root, argv = _setup(made, tmp_path, what)
    before = (root / kept).read_bytes()
    capsys.readouterr()
    with monkeypatch.context() as m:
        _fault(m, kind, name)
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "No space left on device" in err, err
    assert name.rstrip("_") in err and "free of" in err and "on its filesystem" in err, err
    assert (root / kept).read_bytes() == before
    # the twin: without the fault the same command writes the file anew (the old one held open keeps its inode)
    with open(root / kept, "rb") as old:
        assert main(argv) == 0, capsys.readouterr().err
        assert (root / kept).stat().st_ino != os.fstat(old.fileno()).st_ino


def test_a_write_that_fails_inside_a_folder_output_keeps_the_old_folder(tmp_path, monkeypatch):
    """segment's outputs: one atomic folder (no SAM2 run needed to see its write refused)."""
    from maskattn.segment.output import write_segmentation

    m = np.zeros((2, 3), bool)
    m[0, 0] = True
    write_segmentation(tmp_path / "seg", {0: {1: m}, 1: {1: m}}, names={1: "hand"}, hands=[1], onsets={}, info={}, size=(2, 3))
    before = {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "seg").rglob("*") if p.is_file()}
    with monkeypatch.context() as mp:
        mp.setattr(np, "savez_compressed", lambda *a, **k: (_ for _ in ()).throw(ENOSPC))
        with pytest.raises(MaskAttnError, match="free of .* on its filesystem") as err:
            write_segmentation(tmp_path / "seg", {0: {1: ~m}, 1: {1: m}}, names={1: "hand"}, hands=[1], onsets={},
                               info={}, size=(2, 3), overwrite=True)
    assert str(tmp_path / "seg") in str(err.value)
    assert {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "seg").rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["seg"]  # no temporary left beside it
    write_segmentation(tmp_path / "seg", {0: {1: ~m}, 1: {1: m}}, names={1: "hand"}, hands=[1], onsets={}, info={},
                       size=(2, 3), overwrite=True)  # the twin: without the fault it is replaced
    assert {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "seg").rglob("*") if p.is_file()} != before


def test_a_failed_swap_of_a_folder_output_puts_the_old_one_back(tmp_path, monkeypatch):
    from maskattn.atomic import atomic_dir

    with atomic_dir(tmp_path / "o") as tmp:
        (tmp / "a.txt").write_text("old")
    with monkeypatch.context() as m:
        m.setattr(os, "replace", _replace_fails_for("o"))  # the new folder cannot take the name
        with pytest.raises(MaskAttnError, match="No space left"):
            with atomic_dir(tmp_path / "o", overwrite=True) as tmp:
                (tmp / "a.txt").write_text("new")
    assert (tmp_path / "o/a.txt").read_text() == "old"
    with atomic_dir(tmp_path / "o", overwrite=True) as tmp:  # the twin
        (tmp / "a.txt").write_text("new")
    assert (tmp_path / "o/a.txt").read_text() == "new"


def test_other_errors_inside_a_write_pass_unchanged(tmp_path):
    """Only what the OS refuses becomes the write error; a bad value keeps its own message."""
    from maskattn.atomic import atomic_path

    with pytest.raises(KeyError):
        with atomic_path(tmp_path / "x.txt"):
            raise KeyError("not a write")
    with pytest.raises(MaskAttnError, match="free of"):
        with atomic_path(tmp_path / "x.txt"):
            raise OSError(errno.EROFS, "Read-only file system")


def test_the_write_error_is_also_an_oserror_with_its_errno(tmp_path):
    """Code that caught the OSError of a full disk keeps catching it."""
    from maskattn.atomic import atomic_path
    from maskattn.errors import WriteError

    with pytest.raises(OSError) as err:
        with atomic_path(tmp_path / "x.txt"):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert isinstance(err.value, WriteError) and isinstance(err.value, MaskAttnError)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(tmp_path / "x.txt")
