"""A cell on the twin-server for the recording tests: the server (with the gripper's URCap
socket), the ur5 configuration naming it and two cameras from video files."""

import pytest
from support.cells import ur5_config
from support.twin_server import free_loopback_host, start_twin_server
from support.video import write_video


@pytest.fixture
def cell(tmp_path):
    """``(host, config_path)`` with a twin-server running on ``host``."""
    for cam in ("scene", "wrist"):
        write_video(tmp_path / f"{cam}.avi", n_frames=20, size=(64, 64), fps=30.0)
    host = free_loopback_host()
    config = tmp_path / "cell.toml"
    config.write_text(ur5_config(host=host, servo="controller_watchdog_hz = 0.5\n",
                                 extra="[teleop]\nmax_speed_m_s = 0.1\nmax_accel_m_s2 = 0.5\n"))
    with start_twin_server(host, series="cb", extra_args=("--gripper",)) as server:
        yield host, config, server
