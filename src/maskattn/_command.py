"""The ``maskattn`` console script: the command line where the ``recon`` extra is installed; in a core install, the
message naming the extra on stderr and exit status 2 (as the CLI answers any ``MaskAttnError``). On the top floor
with ``cli`` (tests/test_layering.py): nothing imports it."""

from __future__ import annotations

import sys

from maskattn.errors import MissingExtraError


def main(argv: list[str] | None = None) -> int:
    try:
        from maskattn.cli.main import main as cli_main
    except MissingExtraError as err:
        print(f"maskattn: {err}", file=sys.stderr)
        return 2
    return cli_main(argv)
