"""sim_eval test settings: one torch thread, and EGL for offscreen rendering.

MuJoCo fixes its GL backend when it is first imported, so the choice is made
here, before any test module imports ``mujoco`` directly.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

torch.set_num_threads(1)
