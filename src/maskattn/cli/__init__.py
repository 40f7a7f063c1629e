"""``maskattn`` on the command line: one module per command, ``main`` in ``maskattn.cli.main``."""

from maskattn.cli.main import build_parser, main

__all__ = ["main", "build_parser"]
