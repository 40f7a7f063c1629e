"""The main job (``make demo``): the masking proof on the stand-in model (the pipeline grows here)."""

from __future__ import annotations

import runpy
from pathlib import Path

if __name__ == "__main__":
    runpy.run_path(str(Path(__file__).with_name("quickstart.py")), run_name="__main__")
