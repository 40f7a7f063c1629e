"""``make test-core``'s type check, in the venv with the core alone: ``mypy --strict`` passes on the public face as a
dependent uses it (public_face.py and examples/downstream) against the installed wheel, and reports the twin's
misuse from maskattn's own annotations (which a missing ``py.typed`` would turn into one import-untyped error).
mypy checks the callers, not maskattn's own modules (errors inside an installed package are not reported)."""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
ARGS = ["--strict", "--cache-dir", str(Path(sys.prefix) / "mypy-cache"),  # kept with the venv
        "--python-version", f"{sys.version_info.major}.{sys.version_info.minor}"]


def main() -> None:
    from mypy import api  # here: the suite's doctest collection imports this file where mypy is not installed

    out, err, status = api.run([*ARGS, str(HERE / "public_face.py"), str(ROOT / "examples/downstream/src")])
    assert status == 0, out + err
    print("mypy --strict, public face and examples/downstream:", out.strip().splitlines()[-1])
    out, err, status = api.run([*ARGS, str(HERE / "twin_misuse.py")])
    assert status == 1 and "[arg-type]" in out and "[assignment]" in out and "import-untyped" not in out, out + err
    print("twin: mypy reports the misuse:", out.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
