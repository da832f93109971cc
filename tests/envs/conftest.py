"""One task env on the sim cell's configuration per module (each test resets it)."""

import pytest

from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.task_env import TaskEnv


@pytest.fixture(scope="module")
def env():
    e = TaskEnv(load_config())
    yield e
    e.close()
