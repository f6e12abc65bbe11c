"""``python -m manager.cli``: the same as ``coral-pull``."""

from manager.cli import main

raise SystemExit(main())
