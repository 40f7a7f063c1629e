"""Third-party chatter is held back during a command, counted in one line, and shown with ``--verbose``; our
own warnings stay visible in one wording (issue 24 point 6: "DA3's ANSI [INFO ] lines on stdout for every
chunk, torch and SAM2 warnings, warnings echoing a source line").

The command runs in a subprocess so that stdout, stderr and the warning machinery are the CLI user's, not
pytest's (which records warnings itself)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from maskattn.cli.main import build_parser

SRC = str(Path(__file__).parents[1] / "src")

# a command that makes the noise of a DA3 chunk, a torch warning (issued from torch's own file), a SAM2 log
# record, and one of our own RunWarnings, then prints its own result line
SCRIPT = r"""
import logging, sys
import importlib
cli = importlib.import_module('maskattn.cli.main')  # the module whose build_parser binds the commands

def noisy(args):
    from depth_anything_3.utils.logger import logger
    logger.info("Selecting reference view using strategy: saddle_balanced")
    exec(compile("import warnings\nwarnings.warn('torch.cuda.amp.autocast is deprecated', FutureWarning)",
                 "/site-packages/torch/amp/fake.py", "exec"), {"__name__": "torch.amp.fake"})
    logging.getLogger("sam2.sam2_video_predictor").warning("cannot import name '_C' from 'sam2'")
    from maskattn.signals import emit
    emit([{"check": "chunk_scale", "message": "chunk scales outside 0.001..1000 of the first chunk's"}])
    print("our own result line")

cli.cmd_synth = noisy
sys.exit(cli.main(sys.argv[1:]))
"""

needs_da3 = pytest.mark.skipif(importlib.util.find_spec("depth_anything_3") is None, reason="depth_anything_3 not installed")


def _run(tmp_path, *extra):
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "PYTHONWARNINGS": "default"}
    done = subprocess.run([sys.executable, "-c", SCRIPT, "synth", "--out", str(tmp_path / "s"), *extra],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout, done.stderr


@needs_da3
def test_third_party_lines_are_hidden_and_counted_ours_stay_in_one_wording(tmp_path):
    out, err = _run(tmp_path)
    assert out == "our own result line\n"  # no DA3 [INFO ] line, no ANSI colour on stdout
    assert "maskattn: warning: chunk scales outside 0.001..1000 of the first chunk's [chunk_scale]\n" in err
    assert err.count("chunk scales outside") == 1 and "emit(" not in err and "warnings.warn(" not in err  # no echoed source
    assert "torch.cuda.amp" not in err and "_C" not in err
    assert err.rstrip().endswith("maskattn: 3 lines of third-party output hidden (--verbose shows them)")


@needs_da3
def test_verbose_shows_what_the_quiet_run_hid(tmp_path):
    """Twin: the same command with --verbose prints everything the quiet run counted."""
    out, err = _run(tmp_path, "--verbose")
    assert "[INFO ] Selecting reference view" in out
    assert "FutureWarning: torch.cuda.amp.autocast is deprecated" in err
    assert "cannot import name '_C' from 'sam2'" in err
    assert "chunk scales outside" in err and "hidden" not in err


def test_every_command_accepts_verbose():
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    lacking = [name for name, p in sub.choices.items() if "--verbose" not in p._option_string_actions]
    assert sub.choices and lacking == []
