"""``python -m registry.cli``: the same as ``coral``."""

import sys

from registry.cli import main

sys.exit(main())
