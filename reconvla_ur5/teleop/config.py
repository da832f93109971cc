"""The ``[teleop]`` section of a cell's configuration: how fast an operator may drive the TCP.

Speeds are the command at full deflection (a SpaceMouse pushed to its stop, a key held);
the accelerations bound how fast the command may change, so a key press or a release ramps
instead of jerking the arm. The safety layer (``[safety]``: step clamp, workspace box, IK
reach) still judges every target, as it does the policy's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# A hand-guided demonstration is slow work near a table; UR's collaborative default for a
# reduced-mode tool speed is 0.25 m/s, and nothing here needs more.
MAX_TELEOP_SPEED_M_S = 0.25
MAX_TELEOP_ANGULAR_RAD_S = 1.0


@dataclass(frozen=True)
class TeleopConfig:
    """``max_speed_m_s`` / ``max_angular_rad_s``: TCP speed at full deflection (base frame);
    ``max_accel_m_s2`` / ``max_angular_accel_rad_s2``: how fast the commanded speed changes;
    ``release_timeout_s``: a device silent this long counts as released (the arm stops) —
    a terminal reports a held key only through its auto-repeat, whose first repeat comes
    after 0.25–0.6 s; ``deadzone``: deflections below this fraction are zero."""

    max_speed_m_s: float = 0.08
    max_angular_rad_s: float = 0.4
    max_accel_m_s2: float = 0.4
    max_angular_accel_rad_s2: float = 2.0
    release_timeout_s: float = 0.6
    deadzone: float = 0.1

    def __post_init__(self):
        bounds = {"max_speed_m_s": MAX_TELEOP_SPEED_M_S, "max_angular_rad_s": MAX_TELEOP_ANGULAR_RAD_S,
                  "max_accel_m_s2": 5.0, "max_angular_accel_rad_s2": 20.0, "release_timeout_s": 2.0,
                  "deadzone": 0.9}
        for name, high in bounds.items():
            value = getattr(self, name)
            low_ok = value >= 0 if name == "deadzone" else value > 0
            if not (isinstance(value, (int, float)) and math.isfinite(value) and low_ok and value <= high):
                raise ValueError(f"teleop.{name}: expected a number in {'[' if name == 'deadzone' else '('}0, {high}], "
                                 f"got {value!r}")
