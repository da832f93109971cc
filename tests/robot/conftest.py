"""The robot tests' Pinocchio model of the UR5 (loaded once per module)."""

import pytest

from reconvla_ur5.robot.kinematics import Kinematics


@pytest.fixture(scope="module")
def kin():
    return Kinematics()
