"""Shared test set-up: one torch thread (2-core machines; see docs/conventions.md), headless GL, and a
check that no test leaves the process real-time."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _scheduling_stays_normal():
    """Every thread started after a test inherits the main thread's scheduling: one left
    SCHED_FIFO (SVT-AV1 and ur_rtde can do that, see policy/dataset.py) starved the panel
    tests until CI ran out of time. Fail the test that did it instead."""
    yield
    assert os.sched_getscheduler(0) == os.SCHED_OTHER, "this test left the main thread real-time (SCHED_FIFO/RR)"


@pytest.fixture(scope="session")
def arm_demos(tmp_path_factory):
    """Four episodes recorded through ``record-demos --robot ur5 --teleop keyboard`` against the
    twin-server, the first session killed mid-episode (``support.arm_demos``); shared by the
    recorder's tests and the fine-tune test, which trains on them."""
    from support.arm_demos import record_with_a_kill

    return record_with_a_kill(tmp_path_factory.mktemp("arm_demos"))
