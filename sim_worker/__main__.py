"""`python -m sim_worker`: see `sim_worker.cli`."""

import os
import sys

# MuJoCo chooses its OpenGL backend at import; offscreen rendering (--render) needs EGL here.
os.environ.setdefault("MUJOCO_GL", "egl")

from sim_worker.cli import main  # noqa: E402  (after the environment is set)

sys.exit(main())
