"""``python -m sim_eval.cli``: the same as ``coral-eval``."""

import sys

from sim_eval.cli import main

sys.exit(main())
