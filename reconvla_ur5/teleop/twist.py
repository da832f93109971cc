"""From the operator's device to the 7-D action of one decision: a TCP twist, ramped.

The device's axes are fractions of the ``[teleop]`` speeds; the commanded twist moves toward
them by at most the configured accelerations per decision (so a press or a release ramps: a
release from full speed stops within ``max_speed²/(2·max_accel)`` — 8 mm at the defaults);
without the deadman the goal is zero. One decision's action is the twist times the decision
time, in the base frame — the same ``[dx, dy, dz, drx, dry, drz, grip]`` a policy emits
(``conventions.action_from_target``), so the arm's safety layer judges it the same way.
"""

from __future__ import annotations

import numpy as np

from reconvla_ur5.teleop.config import TeleopConfig
from reconvla_ur5.teleop.devices import DeviceState

SPEED_STEPS = (0.25, 0.5, 0.75, 1.0)   # the operator's speed scale, changed with faster / slower


def _toward(current: np.ndarray, goal: np.ndarray, max_change: float) -> np.ndarray:
    """``current`` moved toward ``goal`` by at most ``max_change`` (Euclidean norm)."""
    delta = goal - current
    norm = float(np.linalg.norm(delta))
    return goal.copy() if norm <= max_change else current + delta * (max_change / norm)


class TwistRamp:
    """The commanded TCP twist ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s; base frame)."""

    def __init__(self, config: TeleopConfig, dt_s: float):
        self.config, self.dt_s = config, float(dt_s)
        self.twist = np.zeros(6)
        self.scale_index = len(SPEED_STEPS) - 2

    @property
    def speed_scale(self) -> float:
        return SPEED_STEPS[self.scale_index]

    def faster(self) -> None:
        self.scale_index = min(self.scale_index + 1, len(SPEED_STEPS) - 1)

    def slower(self) -> None:
        self.scale_index = max(self.scale_index - 1, 0)

    def stop(self) -> None:
        """Zero at once (a fault or a halt: the arm was stopped by other means)."""
        self.twist = np.zeros(6)

    def step(self, device: DeviceState) -> np.ndarray:
        """Advance one decision; returns the twist to execute over it."""
        c = self.config
        goal = np.zeros(6)
        if device.deadman:
            goal[:3] = device.axes[:3] * c.max_speed_m_s * self.speed_scale
            goal[3:] = device.axes[3:] * c.max_angular_rad_s * self.speed_scale
            # A diagonal push is no faster than a straight one.
            for part, limit in ((slice(0, 3), c.max_speed_m_s), (slice(3, 6), c.max_angular_rad_s)):
                norm = float(np.linalg.norm(goal[part]))
                if norm > limit * self.speed_scale:
                    goal[part] *= limit * self.speed_scale / norm
        self.twist[:3] = _toward(self.twist[:3], goal[:3], c.max_accel_m_s2 * self.dt_s)
        self.twist[3:] = _toward(self.twist[3:], goal[3:], c.max_angular_accel_rad_s2 * self.dt_s)
        return self.twist.copy()

    def action(self, grip: float) -> np.ndarray:
        """The current twist as one decision's 7-D action (float32)."""
        return np.concatenate([self.twist * self.dt_s, [float(grip)]]).astype(np.float32)
