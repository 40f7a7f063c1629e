"""Run inside a venv where maskattn is installed without extras (``make test-core``): the core install is honest.

- maskattn's declared dependencies, without extras, are torch and numpy;
- none of the ``recon`` extra's modules is installed (nothing pulled them in), a pipeline import raises
  ``MissingExtraError`` naming ``pip install 'maskattn[recon]'``, and the ``maskattn`` command says the same and
  exits with 2;
- it prints the installed size of maskattn and of numpy, and the import time of the public face.
"""

from __future__ import annotations

import importlib.metadata as md
import importlib.util
import re
import subprocess
import sys
from pathlib import Path


def _size(dist: str) -> int:
    files = md.distribution(dist).files or []
    return sum(Path(f.locate()).stat().st_size for f in files if Path(f.locate()).is_file())


def main() -> None:
    requires = [r for r in md.requires("maskattn") or [] if "extra ==" not in r]
    names = sorted(re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in requires)
    assert names == ["numpy", "torch"], requires

    from maskattn.extras import EXTRAS

    present = [m for m in EXTRAS["recon"] if importlib.util.find_spec(m) is not None]
    assert present == [], f"the core venv has the recon extra's {present}: something pulled them in"

    # in fresh processes: torch's own import, then what `from maskattn import mask_dynamic, verify` adds to it
    code = ("import time; t0 = time.perf_counter(); import torch; t1 = time.perf_counter(); "
            "from maskattn import mask_dynamic, verify; t2 = time.perf_counter(); print(t1 - t0, t2 - t1)")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
            for _ in range(3)]
    torch_s, ours_s = (sorted(float(r[i]) for r in runs)[1] for i in (0, 1))
    from maskattn.errors import MissingExtraError

    try:
        import maskattn.recon  # noqa: F401
    except MissingExtraError as err:
        assert "pip install 'maskattn[recon]'" in str(err), err
    else:
        raise AssertionError("maskattn.recon imported without the recon extra")

    script = Path(sys.executable).with_name("maskattn")  # the console script a core install has too
    answer = subprocess.run([str(script), "--help"], capture_output=True, text=True)
    assert answer.returncode == 2 and "pip install 'maskattn[recon]'" in answer.stderr, answer

    import numpy
    import torch

    print(f"core install: maskattn {md.version('maskattn')} {_size('maskattn') / 1e6:.2f} MB, "
          f"numpy {numpy.__version__} {_size('numpy') / 1e6:.1f} MB, torch {torch.__version__}; "
          f"import (median of 3 fresh processes): torch {torch_s:.2f} s, then `from maskattn import mask_dynamic, "
          f"verify` {ours_s:.3f} s")


if __name__ == "__main__":
    main()
