"""UR5 constants in one place: the model both MuJoCo and Pinocchio load, and its rates.

The model is example-robot-data's CB-series UR5 URDF (docs/conventions.md): d1=0.089159, a2=0.425,
a3=0.39225, d4=0.10915, d5=0.09465, d6=0.0823; joint limits ±2π, elbow ±π.
"""

from __future__ import annotations

import sysconfig
from pathlib import Path

JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
               "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
TOOL_FRAME = "tool0"
BASE_FRAME = "base_link"

# Servo-stream rates of the two controller generations (Hz).
CONTROL_RATE_HZ = {"cb": 125.0, "e": 500.0}
# UR's rule: a protective stop may be unlocked from the dashboard this long after it occurred (s).
UNLOCK_DELAY_S = 5.0


def description_dir() -> Path:
    """example-robot-data's ``ur_description`` folder (a data-only wheel under cmeel.prefix)."""
    root = Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share" / "example-robot-data"
    path = root / "robots" / "ur_description"
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: example-robot-data is not installed (pip install example-robot-data==6.0.0)")
    return path


def urdf_path() -> Path:
    """The UR5 URDF that MuJoCo and Pinocchio both load."""
    return description_dir() / "urdf" / "ur5_robot.urdf"
