"""The ramped twist: speed and acceleration bounds, release-to-stop distance, the action it makes."""

import numpy as np
import pytest

from reconvla_ur5.conventions import action_from_target, target_from_action
from reconvla_ur5.teleop.config import TeleopConfig
from reconvla_ur5.teleop.devices import DeviceState
from reconvla_ur5.teleop.twist import SPEED_STEPS, TwistRamp

CFG = TeleopConfig(max_speed_m_s=0.1, max_angular_rad_s=0.5, max_accel_m_s2=0.5, max_angular_accel_rad_s2=2.0)
DT = 0.1
PUSH = DeviceState([1, 1, 0, 0, 0, 1], True)


def _full_speed() -> TwistRamp:
    ramp = TwistRamp(CFG, DT)
    while ramp.speed_scale < 1.0:
        ramp.faster()
    return ramp


def test_ramps_up_within_the_acceleration_and_caps_the_speed():
    ramp = _full_speed()
    speeds = [np.linalg.norm(ramp.step(PUSH)[:3]) for _ in range(10)]
    np.testing.assert_allclose(speeds[:2], [0.05, 0.1])          # 0.5 m/s² × 0.1 s per decision
    assert max(speeds) == pytest.approx(0.1)                      # diagonal: no faster than straight
    tw = ramp.twist
    assert tw[0] == pytest.approx(tw[1]) and tw[2] == 0 and tw[5] == pytest.approx(0.5)


def test_release_stops_within_the_stated_distance():
    ramp = _full_speed()
    for _ in range(10):
        ramp.step(PUSH)
    travelled, steps = 0.0, 0
    while np.any(ramp.step(DeviceState()) != 0):
        travelled += np.linalg.norm(ramp.twist[:3]) * DT
        steps += 1
    assert steps <= 2
    assert travelled <= CFG.max_speed_m_s ** 2 / (2 * CFG.max_accel_m_s2) + 1e-9   # 1 cm here


def test_the_speed_scale_and_the_deadman():
    ramp = TwistRamp(CFG, DT)
    start = ramp.speed_scale
    ramp.slower(), ramp.slower(), ramp.slower(), ramp.slower()
    assert ramp.speed_scale == SPEED_STEPS[0] < start
    for _ in range(20):
        ramp.step(DeviceState([1, 0, 0, 0, 0, 0], True))
    assert ramp.twist[0] == pytest.approx(CFG.max_speed_m_s * SPEED_STEPS[0])
    # Axes without the deadman move nothing.
    ramp = TwistRamp(CFG, DT)
    assert not ramp.step(DeviceState([1, 0, 0, 0, 0, 0], False)).any()


def test_the_action_is_the_twist_over_one_decision():
    ramp = _full_speed()
    ramp.step(DeviceState([0, 0, -1, 0, 0, 1], True))
    a = ramp.action(grip=1.0)
    assert a.dtype == np.float32 and a.shape == (7,) and a[6] == 1.0
    tcp = np.array([0.45, 0.0, 0.30, 2.2214, -2.2214, 0.0])
    target, grip = target_from_action(tcp, a)
    assert target[2] == pytest.approx(0.30 - 0.05 * DT, abs=1e-7)      # 0.05 m/s down for 0.1 s
    np.testing.assert_allclose(action_from_target(tcp, target, grip), a, atol=1e-6)


def test_stop_zeroes_at_once():
    ramp = _full_speed()
    ramp.step(PUSH)
    ramp.stop()
    assert not ramp.twist.any()


@pytest.mark.parametrize("key,value", [("max_speed_m_s", 0.5), ("max_speed_m_s", 0.0), ("deadzone", 1.0),
                                       ("release_timeout_s", float("inf")), ("max_accel_m_s2", -1.0)])
def test_config_bounds(key, value):
    with pytest.raises(ValueError, match=f"teleop.{key}"):
        TeleopConfig(**{key: value})
