"""``python -m maskattn.cli``."""

import sys

from maskattn.cli.main import main

sys.exit(main())
