"""No output path of any command is, contains or lies inside one of its inputs, checked before any work, and a
folder output replaces only a folder that the same command wrote (issue 28, point 4).

Every row is a case the issue found destroying or mixing with an input at exit 0. Each checks the exit code,
that the message names both paths, and that the input is byte-for-byte as it was. Twins: with the check
monkeypatched away the same call does write onto the input; a folder the command wrote before is replaced.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from maskattn import guards
from maskattn.cli.main import main


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A synth folder, its prior and one evaluated run (read-only for the rows: each copies what it may touch)."""
    d = tmp_path_factory.mktemp("apart")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "12", "--size", "16", "24"]) == 0
    (d / "onsets.json").write_text(json.dumps({"3": [[2, 6]]}))
    assert main(["prior", "--instances", str(d / "s" / "instances"), "--hands", "hand", "--onsets",
                 str(d / "onsets.json"), "--out", str(d / "p")]) == 0
    assert main(["reconstruct", "--model", "simulated", "--frames", str(d / "s" / "frames"), "--variant", "none", "--chunk", "8", "--overlap",
                 "4", "--out", str(d / "run")]) == 0
    assert main(["eval", str(d / "run")]) == 0
    return d


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _recon(d, out, *extra):
    return ["reconstruct", "--model", "simulated", "--frames", str(d / "s" / "frames"), "--variant", "none", "--chunk", "8", "--overlap", "4",
            "--out", str(out), *extra]


# (name, argv from (copied folder t, the fixture's folder d), the input that must stay, fragment of the message)
ROWS = [
    ("export --colmap RUN", lambda t, d: ["export", str(t / "run"), "--colmap", str(t / "run"), "--overwrite"],
     "run", "--colmap {t}/run is the run {t}/run"),
    ("export --colmap RUN/chunks", lambda t, d: ["export", str(t / "run"), "--colmap", str(t / "run" / "chunks"),
                                                 "--overwrite"], "run", "lies inside the run"),
    ("export --colmap PARENT", lambda t, d: ["export", str(t / "run"), "--colmap", str(t), "--overwrite"],
     "run", "contains the run"),
    ("export --glb RUN/fused.ply", lambda t, d: ["export", str(t / "run"), "--glb", str(t / "run" / "fused.ply"),
                                                 "--overwrite"], "run", "--glb {t}/run/fused.ply lies inside the run"),
    ("view --rrd RUN/trajectory.txt", lambda t, d: ["view", str(t / "run"), "--rrd", str(t / "run" / "trajectory.txt"),
                                                    "--overwrite"], "run", "--rrd {t}/run/trajectory.txt lies inside"),
    ("compare --out RUN (its compare.* would land among the run's files)",
     lambda t, d: ["compare", str(t / "run"), "--out", str(t / "run")], "run", "lies inside the run"),
    ("compare --out RUN/chunks", lambda t, d: ["compare", str(t / "run"), "--out", str(t / "run" / "chunks")],
     "run", "lies inside the run"),
    ("segment --out FRAMES", lambda t, d: ["segment", "--frames", str(t / "s" / "frames"), "--prompts",
                                           str(t / "prompts.json"), "--out", str(t / "s" / "frames"), "--random-init",
                                           "--overwrite"], "s", "--out {t}/s/frames is --frames"),
    ("segment --out the frames' parent", lambda t, d: ["segment", "--frames", str(t / "s" / "frames"), "--prompts",
                                                       str(t / "prompts.json"), "--out", str(t / "s"), "--random-init",
                                                       "--overwrite"], "s", "contains --frames"),
    ("reconstruct --out FRAMES", lambda t, d: _recon(t, t / "s" / "frames"), "s", "--out {t}/s/frames is --frames"),
    ("reconstruct --out the prior", lambda t, d: _recon(t, t / "p" / "cumulative", "--masks", str(t / "p" / "cumulative"),
                                                        "--variant", "cumulative"), "p", "is --masks"),
    ("reconstruct --out inside another run's chunks/", lambda t, d: _recon(t, t / "run" / "chunks" / "new"), "run",
     "lies inside the run folder {t}/run"),
    ("prior --out INSTANCES", lambda t, d: ["prior", "--instances", str(t / "s" / "instances"), "--hands", "hand",
                                            "--onsets", str(d / "onsets.json"), "--out", str(t / "s" / "instances"),
                                            "--overwrite"], "s", "is --instances"),
]


def _scratch(made, tmp_path) -> Path:
    for name in ("s", "p", "run"):
        shutil.copytree(made / name, tmp_path / name)
    (tmp_path / "prompts.json").write_text(json.dumps({"objects": [{"id": 1, "name": "hand", "hand": True, "onset": 0,
                                                                    "prompts": [{"frame": 0, "points": [[5, 5]],
                                                                                 "labels": [1]}]}]}))
    return tmp_path


@pytest.mark.parametrize("name, argv, kept, fragment", ROWS, ids=[r[0] for r in ROWS])
def test_an_output_on_an_input_is_refused_before_any_work(made, tmp_path, capsys, name, argv, kept, fragment):
    t = _scratch(made, tmp_path)
    before = snapshot(t / kept)
    capsys.readouterr()
    assert main(argv(t, made)) == 2
    err = capsys.readouterr().err
    assert fragment.format(t=t) in err and "Traceback" not in err, err
    assert snapshot(t / kept) == before


def test_a_symlink_to_the_run_is_seen_through(made, tmp_path, capsys):
    t = _scratch(made, tmp_path)
    os.symlink(t / "run", t / "alias")
    before = snapshot(t / "run")
    assert main(["export", str(t / "run"), "--colmap", str(t / "alias"), "--overwrite"]) == 2
    assert "--colmap" in capsys.readouterr().err and snapshot(t / "run") == before


def test_manifest_runs_are_checked_against_each_others_inputs_before_the_first(made, tmp_path, capsys):
    t = _scratch(made, tmp_path)
    runs = [{"frames": str(t / "s" / "frames"), "out": str(t / "a")},
            {"frames": str(t / "s" / "frames"), "out": str(t / "a" / "nested")}]
    (t / "m.json").write_text(json.dumps({"runs": runs}))
    assert main(["reconstruct", "--model", "simulated", "--manifest", str(t / "m.json"), "--variant", "none", "--chunk", "8",
                 "--overlap", "4"]) == 2
    assert "contains the --out of another run" in capsys.readouterr().err
    assert not (t / "a").exists()  # run 0 did not start


# ------------------------------------------------------------------ twins: without the check, the input is hit
def test_twin_without_the_check_view_replaces_the_trajectory(made, tmp_path, monkeypatch):
    pytest.importorskip("rerun")
    t = _scratch(made, tmp_path)
    before = (t / "run" / "trajectory.txt").read_bytes()
    monkeypatch.setattr(guards, "check_apart", lambda *a, **k: None)
    assert main(["view", str(t / "run"), "--rrd", str(t / "run" / "trajectory.txt"), "--overwrite"]) == 0
    assert (t / "run" / "trajectory.txt").read_bytes() != before


def test_twin_without_the_check_reconstruct_writes_among_the_frames(made, tmp_path, monkeypatch):
    t = _scratch(made, tmp_path)
    monkeypatch.setattr(guards, "check_apart", lambda *a, **k: None)
    from maskattn.recon import rerun  # the rerun rule refuses a folder reconstruct did not write, too: off as well

    monkeypatch.setattr(rerun, "decide", lambda out, *a, **k: rerun.Plan(Path(out), Path(out)))
    assert main(_recon(t, t / "s" / "frames")) == 0
    assert (t / "s" / "frames" / "summary.json").exists()


def test_compare_checks_the_json_and_png_it_writes_beside_out(made, tmp_path, capsys):
    run = Path(shutil.copytree(made / "run", tmp_path / "r.json"))  # a run named as --out's .json sibling
    before = snapshot(run)
    assert main(["compare", str(run), "--out", str(tmp_path / "r.md")]) == 2
    assert f"--out's .json {tmp_path / 'r.json'} is the run" in capsys.readouterr().err
    assert snapshot(run) == before


def test_twin_outputs_beside_their_inputs_are_written(made, tmp_path):
    t = _scratch(made, tmp_path)
    assert main(["compare", str(t / "run"), "--out", str(t / "compare.md")]) == 0
    assert main(["export", str(t / "run"), "--colmap", str(t / "colmap")]) == 0


# ------------------------------------------------------------------ folder outputs replace only their own
@pytest.mark.parametrize("argv", [
    lambda t: ["synth", "--out", str(t), "--num-frames", "6", "--size", "16", "24", "--overwrite"],
    lambda t: ["export", str(t.parent / "run"), "--colmap", str(t), "--overwrite"],
], ids=["synth", "export --colmap"])
def test_overwrite_replaces_only_a_folder_the_command_wrote(made, tmp_path, capsys, argv):
    t = _scratch(made, tmp_path)
    mine = t / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(argv(mine)) == 2
    assert "maskattn replaces only a folder it wrote" in capsys.readouterr().err
    assert snapshot(mine) == {"notes.txt": b"keep"}
    # twin: the folder the same command wrote is replaced
    ours = t / "ours"
    assert main([a for a in argv(ours) if a != "--overwrite"]) == 0
    if argv(ours)[0] == "export":  # issue 39 point 11: an export folder is replaced only when it holds nothing else
        before = {p: q.stat().st_ino for p, q in ((q.relative_to(ours), q) for q in ours.rglob("*")) if q.is_file()}
        assert main(argv(ours)) == 0
        assert all((ours / p).stat().st_ino != ino for p, ino in before.items())  # written anew
        return
    (ours / "notes.txt").write_text("stale")
    assert main(argv(ours)) == 0 and not (ours / "notes.txt").exists()
