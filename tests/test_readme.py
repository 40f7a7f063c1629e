"""The README's "pipeline on your own data" block runs as written (parsed from the README, so it cannot drift)."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
from pathlib import Path

from maskattn.cli import main

ROOT = Path(__file__).parents[1]
SECTION = "## The pipeline on your own data"
TEST_SIZE = ["32", "40"]  # the README says the test runs the block at this --size


def readme_block() -> list[list[str]]:
    """The commands of the first ```bash block of SECTION, continuation lines joined, comments dropped."""
    text = (ROOT / "README.md").read_text()
    assert SECTION in text, f"README lost its section {SECTION!r}"
    after = text[text.index(SECTION):]
    m = re.search(r"```bash\n(.*?)```", after, re.S)
    assert m, f"no ```bash block under {SECTION!r}"
    joined = re.sub(r"\\\n\s*", " ", m.group(1))
    return [shlex.split(ln) for ln in joined.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _strict(path):
    def no_nan(c):
        raise AssertionError(f"{c} in {path}")

    return json.loads(Path(path).read_text(), parse_constant=no_nan)


def test_readme_says_how_to_get_maskattn_on_the_path():
    cmds = readme_block()
    assert cmds[0] == ["source", ".venv/bin/activate"], "the block must start by activating the venv make created"
    # so .venv/bin/maskattn exists after the install (regex: tomllib is Python ≥ 3.11)
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'^\[project\.scripts\]\nmaskattn = "maskattn\.cli:main"', pyproject, re.M)
    assert all(c[0] in ("maskattn", ".venv/bin/maskattn") for c in cmds[1:])
    assert cmds[1][:2] == ["maskattn", "synth"], "a fresh clone has no data: the block must synthesise some first"
    assert f"`--size {' '.join(TEST_SIZE)}`" in (ROOT / "README.md").read_text()


def test_readme_pipeline_block_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the block's relative paths, as from the repository root of a fresh clone
    have = {"view": importlib.util.find_spec("rerun") is not None,
            "export": importlib.util.find_spec("trimesh") is not None}
    ran = []
    for cmd in readme_block()[1:]:
        args = list(cmd[1:])
        if args[0] == "synth" and "--size" in args:
            i = args.index("--size")
            args[i + 1:i + 3] = TEST_SIZE
        if args[0] in have and not have[args[0]]:
            continue  # the optional extra is missing here; its own tests skip with the reason
        assert main(args) == 0, f"README command failed: {shlex.join(cmd)}"
        ran.append(args[0])
    assert {"synth", "prior", "reconstruct", "eval", "compare"} <= set(ran)
    summary = _strict("runs/cum/summary.json")
    assert summary["num_chunks"] >= 3, "the README's --chunk/--overlap must give several chunks on its clip"
    # issue 24: the README said "120 frames → 5 chunks" while the run made 6 (a last chunk inside the one before)
    stated = re.search(r"\((\d+) frames → (\d+) chunks\)", (ROOT / "README.md").read_text())
    assert stated, "the README states the block's chunk count"
    assert (summary["num_frames"], summary["num_chunks"]) == (int(stated[1]), int(stated[2]))
    assert Path("runs/cum/overlaps.png").exists() and Path("runs/cum/trajectory.png").exists()
    for run in ("runs/cum", "runs/none"):
        m = _strict(f"{run}/metrics.json")
        assert m["table2"]["e_cen_mean"] is not None
    assert Path("data/prior-cumulative/cumulative").is_dir() and Path("data/prior-dynamic/dynamic").is_dir()
    assert Path("runs/compare/compare.md").exists()
    if have["view"]:
        assert Path("runs/cum.rrd").stat().st_size > 0
    if have["export"]:
        assert Path("runs/cum.glb").exists() and Path("runs/cum-colmap/sparse/0/images.txt").exists()
