"""PDDM (Nagabandi et al., CoRL 2019) rebuilt from TorchRL parts.

Importing the package selects MuJoCo's headless EGL renderer unless ``MUJOCO_GL`` is already
set, so that rendering works on machines without a display.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
