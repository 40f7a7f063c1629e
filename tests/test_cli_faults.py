"""The CLI fault table: every bad input of `synth`, `prior` and `reconstruct` ends in a MaskAttnError message
and exit 2 — never a traceback, never exit 0 with a silently wrong result (issue 13).

Each row: a name, a function that builds the bad input in a scratch folder and returns the argv, and a
fragment the error message must contain. The eval / compare rows live in their own file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from maskattn.cli.main import main

N, H, W = 12, 16, 24


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A synth folder and its cumulative prior, made once (read-only for the rows)."""
    d = tmp_path_factory.mktemp("faults")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", str(N), "--size", str(H), str(W)]) == 0
    (d / "onsets.json").write_text(json.dumps({"3": [[2, 6]]}))
    assert main(["prior", "--instances", str(d / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(d / "onsets.json"), "--out", str(d / "p")]) == 0
    return d


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _prior(b, t, *, onsets=None, hands="hand", extra=(), instances=None):
    """argv of a `prior` call with an onsets file holding ``onsets`` (a JSON value, or raw text if str)."""
    path = t / "bad_onsets.json"
    if onsets is not None:
        path.write_text(onsets if isinstance(onsets, str) else json.dumps(onsets))
    else:
        path = b / "onsets.json"
    return ["prior", "--instances", str(instances or b / "s" / "instances"), "--hands", hands, "--onsets", str(path),
            "--out", str(t / "out"), *extra]


def _recon(b, t, *extra, frames=None, out=None):
    return ["reconstruct", "--model", "simulated", "--frames", str(frames or b / "s" / "frames"), "--variant", "none", "--chunk", "8",
            "--overlap", "4", "--out", str(out or t / "run"), *extra]


def _file(t, name="a_file"):
    p = t / name
    p.write_text("x")
    return p


def _coco(t, payload):
    p = t / "coco.json"
    p.write_text(json.dumps(payload))
    return p


def _synth_missing(b, t, which):
    s = _copy(b / "s", t / "s")
    (s / "frames" / f"{which:05d}.png").unlink()
    return _recon(b, t, frames=s / "frames")


def _gt_short(b, t):
    lines = (b / "s" / "trajectory_gt.txt").read_text().splitlines()
    p = t / "gt.txt"
    p.write_text("\n".join(lines[:-3]) + "\n")
    return _recon(b, t, "--gt", str(p))


def _real_video(b, t):
    f = _copy(b / "s" / "frames", t / "video" / "frames")
    return _recon(b, t, frames=f)


def _renamed(folder: Path, dst: Path, name) -> Path:
    dst.mkdir(parents=True)
    for p in sorted(folder.glob("*.png")):
        shutil.copy(p, dst / name(int(p.stem)))
    return dst


def _masks_shifted(b, t):  # masks numbered 1..N, frames 0..N-1: same count, other frames
    m = _renamed(b / "p" / "cumulative", t / "m", lambda i: f"{i + 1:05d}.png")
    return ["reconstruct", "--model", "simulated", "--frames", str(b / "s" / "frames"), "--masks", str(m), "--variant", "cumulative",
            "--chunk", "8", "--overlap", "4", "--out", str(t / "run")]


def _masks_all_dynamic(b, t):
    from maskattn.prior.io import write_prior_pngs

    write_prior_pngs(np.ones((N, H, W), bool), t / "m")
    return ["reconstruct", "--model", "simulated", "--frames", str(b / "s" / "frames"), "--masks", str(t / "m"), "--variant", "cumulative",
            "--stitch", "dense", "--chunk", "8", "--overlap", "4", "--out", str(t / "run")]


def _masks_wrong_size(b, t):
    from maskattn.prior.io import write_prior_pngs

    write_prior_pngs(np.zeros((N, H, W + 8), bool), t / "m")
    return ["reconstruct", "--model", "simulated", "--frames", str(b / "s" / "frames"), "--masks", str(t / "m"), "--variant", "cumulative",
            "--chunk", "8", "--overlap", "4", "--out", str(t / "run")]


def _frames_gap(b, t):
    f = _copy(b / "s" / "frames", t / "f")
    (f / "00005.png").unlink()
    return _recon(b, t, "--model", "standin", frames=f)


def _frames_unnumbered(b, t):
    f = _renamed(b / "s" / "frames", t / "f", lambda i: f"frame{'abcdefghijklmnop'[i]}.png")
    return _recon(b, t, "--model", "standin", frames=f)


def _frames_duplicate(b, t):
    f = _copy(b / "s" / "frames", t / "f")
    shutil.copy(f / "00007.png", f / "7.png")
    return _recon(b, t, "--model", "standin", frames=f)


def _davis_gap(b, t):
    i = _copy(b / "s" / "instances", t / "inst")
    (i / "00004.png").unlink()
    return _prior(b, t, instances=i, extra=["--names", str(b / "s" / "names.json")])


def _davis_last_missing(b, t):
    i = _copy(b / "s" / "instances", t / "inst")
    (i / f"{N - 1:05d}.png").unlink()
    return _prior(b, t, instances=i, extra=["--frames", str(b / "s" / "frames"), "--names", str(b / "s" / "names.json")])


def _names(b, t, text):
    p = t / "names.json"
    p.write_text(text)
    return _prior(b, t, extra=["--names", str(p)])


SPO = {"start": 2, "end": 6, "subject": "hand", "predicate": "pick up", "object": "cup"}

ROWS = [
    # synth
    ("synth --fps 0", lambda b, t: ["synth", "--out", str(t / "s"), "--num-frames", "4", "--fps", "0"], "--fps > 0"),
    ("synth --fps -30", lambda b, t: ["synth", "--out", str(t / "s"), "--num-frames", "4", "--fps", "-30"], "--fps > 0"),
    ("synth --out a file", lambda b, t: ["synth", "--out", str(_file(t)), "--num-frames", "4"], "which is a file"),
    ("synth --out under a file", lambda b, t: ["synth", "--out", str(_file(t) / "s"), "--num-frames", "4"], "is a file"),
    # prior: onsets
    ("onsets file missing", lambda b, t: _prior(b, t)[:6] + [str(t / "nope.json"), "--out", str(t / "o")],
     "does not exist"),
    ("onsets malformed JSON", lambda b, t: _prior(b, t, onsets="{3: [1, 2"), "valid JSON"),
    ("onsets null", lambda b, t: _prior(b, t, onsets="null"), "onsets JSON as"),
    ("onsets a string", lambda b, t: _prior(b, t, onsets='"soon"'), "onsets JSON as"),
    ("onset null", lambda b, t: _prior(b, t, onsets={"3": None}), "integer frame number"),
    ("onset a string", lambda b, t: _prior(b, t, onsets={"3": "5"}), "integer frame number"),
    ("onset fractional (cumulative)", lambda b, t: _prior(b, t, onsets={"3": 2.5}), "integer frame number"),
    ("window with a string", lambda b, t: _prior(b, t, onsets={"3": [["a", 4]]}), "integer frame number"),
    ("onsets keyed by an unknown name", lambda b, t: _prior(b, t, onsets={"spoon": 3}), "matching a track"),
    ("window beyond the video", lambda b, t: _prior(b, t, onsets={"3": [[5, 500]]}), "within the video"),
    ("onset beyond the video", lambda b, t: _prior(b, t, onsets={"3": N}), "within the video"),
    ("S-P-O start 'abc'", lambda b, t: _prior(b, t, onsets=[{**SPO, "start": "abc"}]), "clip start as a number"),
    ("S-P-O fractional times without --fps", lambda b, t: _prior(b, t, onsets=[{**SPO, "start": 0.5, "end": 1.5}]),
     "integer frame number"),
    ("S-P-O object matching no track", lambda b, t: _prior(b, t, onsets=[{**SPO, "object": "kettle"}]), "name a track"),
    ("S-P-O clip not a record", lambda b, t: _prior(b, t, onsets=[3]), "clip records"),
    ("S-P-O seconds beyond the video", lambda b, t: _prior(b, t, onsets=[{**SPO, "start": 1, "end": 2}],
                                                           extra=["--fps", "30"]), "within the video"),
    ("prior --fps 0", lambda b, t: _prior(b, t, extra=["--fps", "0"]), "--fps > 0"),
    # prior: other options
    ("--near-hand 10", lambda b, t: _prior(b, t, extra=["--near-hand", "10"]), "R,TAU"),
    ("--near-hand abc", lambda b, t: _prior(b, t, extra=["--near-hand", "abc"]), "R,TAU"),
    ("--near-hand 10,2", lambda b, t: _prior(b, t, extra=["--near-hand", "10,2"]), "0 <= TAU <= 1"),
    ("--hands ,", lambda b, t: _prior(b, t, hands=","), "at least one hand"),
    ("--hands hand with only a 'handle' track", lambda b, t: _names(b, t, json.dumps({"1": "handle", "2": "jug handle",
                                                                                       "3": "cup", "4": "box"})),
     "matching a track"),
    ("names.json malformed", lambda b, t: _names(b, t, "{1: hand"), "valid JSON"),
    ("names.json a list", lambda b, t: _names(b, t, '["hand", "cup"]'), "names JSON as"),
    ("names.json with a non-numeric key", lambda b, t: _names(b, t, '{"left": "hand"}'), "names JSON as"),
    ("--names missing", lambda b, t: _prior(b, t, extra=["--names", str(t / "nope.json")]), "does not exist"),
    ("COCO without annotations", lambda b, t: _prior(b, t, instances=_coco(t, {"videos": []})), "COCO / YouTube-VIS"),
    ("COCO id a string", lambda b, t: _prior(b, t, instances=_coco(t, {"annotations": [{"id": "x", "segmentations": []}]})),
     "integer track ids"),
    ("COCO segmentations not a list", lambda b, t: _prior(b, t, instances=_coco(t, {"annotations": [
        {"id": 1, "segmentations": 5}]})), "'segmentations' as a list"),
    ("COCO category_id a list", lambda b, t: _prior(b, t, instances=_coco(t, {"annotations": [
        {"id": 1, "category_id": [1], "segmentations": []}], "categories": [{"id": 1, "name": "hand"}]})),
     "integer category_id"),
    ("COCO categories malformed", lambda b, t: _prior(b, t, instances=_coco(t, {"annotations": [],
                                                                                "categories": [{"id": "1"}]})),
     "categories {id: int, name: str}"),
    ("COCO RLE not a record", lambda b, t: _prior(b, t, instances=_coco(t, {"annotations": [
        {"id": 1, "segmentations": ["abc"]}]})), "valid COCO RLE"),
    ("DAVIS folder with a missing frame", _davis_gap, "numbered without gaps"),
    ("DAVIS last frame missing, with --frames", _davis_last_missing, "naming the same frame numbers"),
    ("prior --out a file", lambda b, t: _prior(b, t)[:-1] + [str(_file(t))], "which is a file"),
    ("prior --out under a file", lambda b, t: _prior(b, t)[:-1] + [str(_file(t) / "o")], "is a file"),
    # reconstruct
    ("reconstruct --fps 0", lambda b, t: _recon(b, t, "--fps", "0"), "--fps > 0"),
    ("reconstruct --fps -30", lambda b, t: _recon(b, t, "--fps", "-30"), "--fps > 0"),
    ("reconstruct --fps nan", lambda b, t: _recon(b, t, "--fps", "nan"), "--fps > 0"),
    ("reconstruct --out a file", lambda b, t: _recon(b, t, out=_file(t)), "which is a file"),
    ("reconstruct --out under a file", lambda b, t: _recon(b, t, out=_file(t) / "run"), "is a file"),
    ("reconstruct --gt shorter than the video", _gt_short, "one pose per frame"),
    ("--model simulated on a real video", _real_video, "--model simulated on a `maskattn synth` folder"),
    ("synth folder with a missing middle frame", lambda b, t: _synth_missing(b, t, 5), "numbered without gaps"),
    ("synth folder with the last frame missing", lambda b, t: _synth_missing(b, t, N - 1), "one frame, depth map and pose"),
    ("frames folder with a gap", _frames_gap, "numbered without gaps"),
    ("frame names without numbers", _frames_unnumbered, "end in the frame number"),
    ("two files naming one frame", _frames_duplicate, "one file per frame number"),
    ("masks naming other frames than the frames", _masks_shifted, "naming the same frame numbers"),
    ("masks at another resolution", _masks_wrong_size, "resolution"),
    ("masks folder missing", lambda b, t: _recon(b, t, "--masks", str(t / "nope")), "does not exist"),
    ("overlap < 3", lambda b, t: _recon(b, t)[:-6] + ["--chunk", "8", "--overlap", "2", "--out", str(t / "r")],
     "overlap >= 3"),
    ("overlap = chunk", lambda b, t: _recon(b, t)[:-6] + ["--chunk", "4", "--overlap", "4", "--out", str(t / "r")],
     "chunk > overlap"),
    ("dense stitching on overlaps the prior masks whole", _masks_all_dynamic, "static pixels in the overlap"),
]


@pytest.mark.parametrize("build, fragment", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_input_exits_2_with_a_clear_message(base, tmp_path, capsys, build, fragment):
    argv = build(base, tmp_path)
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert fragment in err and "Traceback" not in err
    assert err.startswith(f"maskattn {argv[0]}: ") and "; got " in err  # what was expected, and what came


def test_rows_touch_no_output(base, tmp_path, capsys):
    """A refused `reconstruct` or `prior` writes nothing: the refusal comes before any work."""
    assert main(_masks_all_dynamic(base, tmp_path)) == 2
    assert not (tmp_path / "run").exists()
    assert main(_prior(base, tmp_path, onsets={"3": [[5, 500]]})) == 2
    assert not (tmp_path / "out").exists()


def _frames_mixed_size(b, t):
    import cv2

    f = _copy(b / "s" / "frames", t / "f")
    cv2.imwrite(str(f / "00009.png"), np.zeros((H, W + 8, 3), np.uint8))
    return _recon(b, t, "--model", "standin", frames=f)


def test_a_frame_of_another_size_is_refused_before_any_chunk_runs(base, tmp_path, capsys):
    assert main(_frames_mixed_size(base, tmp_path)) == 2
    assert "every frame of size" in capsys.readouterr().err and not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["synth", "prior", "reconstruct"])
def test_an_unwritable_out_is_refused(base, tmp_path, capsys, monkeypatch, command):
    """As root every folder is writable, so the permission answer is simulated; the check itself is real."""
    from maskattn.cli import args

    argv = {"synth": ["synth", "--out", str(tmp_path / "s"), "--num-frames", "4"], "prior": _prior(base, tmp_path),
            "reconstruct": _recon(base, tmp_path)}[command]
    monkeypatch.setattr(args.os, "access", lambda path, mode: False)
    assert main(argv) == 2
    assert "is not writable" in capsys.readouterr().err
