"""``python -m sim_eval.demo``: ``coral demo`` without the ``coral`` CLI."""

import sys

from sim_eval.demo.command import main

sys.exit(main())
