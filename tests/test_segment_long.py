"""`maskattn segment` as a user runs it: a fresh process per run, on a clip longer than every interval it uses
(issue 38 point 1: every video of 16 frames or more crashed at the first memory checkpoint, `ValueError: You are
trying to save a non contiguous tensor ... maskmem_pos_enc`, and no test ran a fresh process on such a video).

The clip has 40 frames: more than two checkpoint intervals (``resume.EVERY`` = 16) and more than SAM2's memory
window (7 memory frames, 16 object pointers: 17 frames). SAM2 runs with random weights at input size 64. One
run is stopped by SIGTERM (it ends with one line and exit 130), its rerun by SIGKILL, and a third run finishes:
its files are byte for byte those of an uninterrupted run.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from maskattn.segment.resume import EVERY, staging_path

T, H, W = 40, 32, 40
WINDOW = 17  # SAM2.1 tiny: max(num_maskmem 7 × stride 1, max_obj_ptrs_in_encoder 16) + 1 (sam2._memory_window)
SRC = str(Path(__file__).resolve().parents[1] / "src")
pytestmark = pytest.mark.skipif(importlib.util.find_spec("sam2") is None or importlib.util.find_spec("iopath") is None,
                                reason="sam2 not installed: pip install 'maskattn[segment]'")


def _env():
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _cmd(d, out):
    return [sys.executable, "-m", "maskattn.cli", "segment", "--frames", str(d / "synth" / "frames"), "--prompts",
            str(d / "prompts.json"), "--random-init", "--input-size", "64", "--out", str(out)]


def _files(out) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(Path(out).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    from maskattn.testing.prompts import prompts_from_truth

    d = tmp_path_factory.mktemp("long")
    subprocess.run([sys.executable, "-m", "maskattn.cli", "synth", "--out", str(d / "synth"), "--num-frames", str(T),
                    "--size", str(H), str(W)], env=_env(), check=True, capture_output=True)
    prompts = prompts_from_truth(d / "synth")
    # two objects, ids 1 and 3 (not 0, 1): a hand and an object prompted after frame 0, so both passes run
    prompts["objects"] = [o for o in prompts["objects"] if o["id"] in (1, 3)]
    assert [o["id"] for o in prompts["objects"]] == [1, 3]
    (d / "prompts.json").write_text(json.dumps(prompts))
    ref = d / "ref"
    done = subprocess.run(_cmd(d, ref), env=_env(), capture_output=True, text=True, timeout=600)
    return d, ref, done


def test_a_fresh_process_segments_a_clip_longer_than_every_interval(clip):
    d, ref, done = clip
    assert T > 2 * EVERY and T > WINDOW
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert "propagate in video" not in done.stderr  # SAM2's tqdm bars are hidden without --verbose
    assert len(list((ref / "instances").glob("*.npz"))) == T
    assert not staging_path(ref).exists()


def _wait_for(proc, staging, frames: int, after_next: int = -1, limit: float = 600.0):
    """Until the run has written ``frames`` frames and checkpointed past frame ``after_next``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit:
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before {frames} frames: {proc.stderr.read()}")
        try:
            n = len(list((staging / "frames").glob("*.npz")))
            nxt = json.loads((staging / "state.json").read_text())["next"]
        except (OSError, ValueError, KeyError):
            n, nxt = 0, -1
        if n >= frames and nxt > after_next:
            return nxt
        time.sleep(0.05)
    pytest.fail(f"no {frames} frames within {limit} s")


def test_a_stopped_and_a_killed_run_continue_to_the_uninterrupted_files(clip, tmp_path):
    d, ref, done = clip
    assert done.returncode == 0, done.stderr
    out = tmp_path / "seg"
    staging = staging_path(out)

    first = subprocess.Popen(_cmd(d, out), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    nxt = _wait_for(first, staging, EVERY + 4)  # past the first checkpoint
    first.send_signal(signal.SIGTERM)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 130, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("maskattn segment: interrupted after frame ") and lines[0].endswith(
        f"of {T}; the same command continues where it stopped"), err
    assert not out.exists() and staging.is_dir()  # nothing half-written into --out; the frames kept
    assert not [p for p in staging.rglob("*") if ".part" in p.name]  # no temporary file left

    second = subprocess.Popen(_cmd(d, out), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(second, staging, 2 * EVERY + 4, after_next=nxt)  # continued past the next checkpoint
    second.kill()
    second.communicate(timeout=120)
    assert second.returncode == -signal.SIGKILL and not out.exists()

    third = subprocess.run(_cmd(d, out), env=_env(), capture_output=True, text=True, timeout=600)
    assert third.returncode == 0, third.stderr
    assert not staging.exists()
    got, want = _files(out), _files(ref)
    assert got.keys() == want.keys()
    assert [k for k in want if got[k] != want[k]] == []  # bit-identical to the uninterrupted run
