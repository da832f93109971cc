"""reconvla-ur5: π0 on a UR5 with the ReconVLA reliability layer."""

import os

# Headless rendering everywhere: this runs before any submodule, so before mujoco reads these on import.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
