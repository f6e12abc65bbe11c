"""sim_eval: MuJoCo evaluation suites, a small VLA-shaped policy, training and evaluation jobs.

Headless machines render offscreen through EGL; it is chosen here, before
anything imports ``mujoco`` (the backend is fixed at its import), unless the
caller picked another with ``MUJOCO_GL``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
