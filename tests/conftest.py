"""Shared test set-up: one torch thread (2-core machines; see docs/conventions.md), headless GL, and a
check that no test leaves the process real-time."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _scheduling_stays_normal():
    """Every thread started after a test inherits the main thread's scheduling: one left
    SCHED_FIFO (SVT-AV1 and ur_rtde can do that, see policy/dataset.py) starved the panel
    tests until CI ran out of time. Fail the test that did it instead."""
    yield
    assert os.sched_getscheduler(0) == os.SCHED_OTHER, "this test left the main thread real-time (SCHED_FIFO/RR)"
