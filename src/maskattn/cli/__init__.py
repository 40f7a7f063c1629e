"""``maskattn`` on the command line: one module per command, ``main`` in ``maskattn.cli.main``."""

from maskattn.extras import require

require("recon", "maskattn.cli")  # before any import that needs the extra: one message naming it

from maskattn.cli.main import build_parser, main

__all__ = ["main", "build_parser"]
