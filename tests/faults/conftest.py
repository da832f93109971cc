"""The fault suite's cell, its shared twin-server, the arm monitor and the repeat option.

``--fault-runs N`` runs every fault N times (run 0 is the CI run; the others are marked
``slow``, 10 runs in all by default with ``-m slow``); ``bench/faults.py`` counts them.
"""

import json
import math
import subprocess
import threading
import time

import numpy as np
import pytest
import torch
from support.cells import make_cell, ur5_camera, ur5_config
from support.twin_server import client_command, free_loopback_host, start_twin_server
from support.video import write_video

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.robot.arm import AT_REST_M_S, AT_REST_RAD_S
from reconvla_ur5.twin.constants import HOME_Q_RAD

SLOW_RUNS = 10
HOME_TOLERANCE_RAD = 0.2
SHARED_UNLOCK_DELAY_S = 0.5


def pytest_addoption(parser):
    parser.addoption("--fault-runs", type=int, default=None, help="repeat each fault test N times (tests/faults)")


def pytest_generate_tests(metafunc):
    if "fault_run" in metafunc.fixturenames:
        n = metafunc.config.getoption("fault_runs") or SLOW_RUNS
        metafunc.parametrize("fault_run", [pytest.param(0, id="run0")] +
                             [pytest.param(i, id=f"run{i}", marks=pytest.mark.slow) for i in range(1, n)])


def write_config(cell, name: str, *, policy: str | None = None, scene_camera: str | None = None,
                 max_frame_age_s: float = 2.0, max_hold_steps: int = 5):
    """``cell / name``: the fault cell (configs/ur5.toml's shape: controller watchdog at 2 Hz,
    video-file cameras), with another ``[policy]`` body or scene camera when given."""
    text = ur5_config(servo="controller_watchdog_hz = 2.0\n",
                      loop=f"max_frame_age_s = {max_frame_age_s}\nmax_hold_steps = {max_hold_steps}\n",
                      cameras=(scene_camera or ur5_camera("scene")) + ur5_camera("wrist"),
                      **({} if policy is None else {"policy": policy}))
    (cell / name).write_text(text)
    return name


@pytest.fixture(scope="session")
def cell(tmp_path_factory):
    """The small random cell of ``support.cells`` as a ur5 cell, cameras from looping video files;
    ``ckpt-nan`` is its checkpoint with one weight NaN, ``ur5-camera-dies.toml``
    its scene camera a file that ends after 2 s."""
    root = make_cell(tmp_path_factory.mktemp("faults-cell"))
    for cam in ("scene", "wrist"):
        write_video(root / f"{cam}.avi", n_frames=20, size=(64, 64), fps=30.0)
    write_config(root, "ur5.toml")
    from reconvla_ur5.policy.compact import CompactFlowPolicy

    policy = CompactFlowPolicy.from_checkpoint(root / "ckpt")
    with torch.no_grad():
        next(policy.model.parameters()).view(-1)[0] = float("nan")
    policy.save(root / "ckpt-nan")
    write_config(root, "ur5-nan-ckpt.toml", policy='kind = "compact"\ncheckpoint = "ckpt-nan"\n')
    # A scene camera of 2 s that does not loop: then it delivers nothing, as an unplugged one.
    write_video(root / "scene-2s.avi", n_frames=60, size=(64, 64), fps=30.0)
    write_config(root, "ur5-camera-dies.toml", max_frame_age_s=0.3,
                 scene_camera=ur5_camera("scene", "scene-2s.avi", loop=False))
    return root


@pytest.fixture
def remote_config(cell):
    """``remote_config(port)``: the cell's configuration with its policy served on ``port``."""
    return lambda port: write_config(cell, f"ur5-remote-{port}.toml", policy=(
        f'kind = "remote"\nhost = "127.0.0.1"\nport = {port}\ntimeout_s = 1.0\nconnect_timeout_s = 60.0\n'))


@pytest.fixture
def pipe_camera_config(cell):
    """``pipe_camera_config(fifo, name)``: the cell's configuration with its scene camera read
    from the named pipe ``fifo``, frames stale after 0.3 s and up to 30 holds in a row."""
    return lambda fifo, name: write_config(
        cell, name, max_frame_age_s=0.3, max_hold_steps=30,
        scene_camera=ur5_camera("scene", str(fifo)))


@pytest.fixture(scope="session")
def shared_server():
    """One twin-server for the faults that leave it running (each run reuploads its script)."""
    with start_twin_server(free_loopback_host(), series="cb", unlock_delay_s=SHARED_UNLOCK_DELAY_S,
                           extra_args=("--gripper",)) as srv:
        yield srv


@pytest.fixture
def server(shared_server):
    """The shared twin-server with its arm near home: the random policy's episodes drift it,
    and run after run they would carry it out of reach (a protective stop, the next run refused)."""
    import rtde_receive

    receive = rtde_receive.RTDEReceiveInterface(shared_server.host)
    try:
        away = max(abs(a - b) for a, b in zip(receive.getActualQ(), HOME_Q_RAD, strict=True))
        stopped = receive.isProtectiveStopped()
    finally:
        receive.disconnect()
    if away > HOME_TOLERANCE_RAD or stopped:
        done = subprocess.run(client_command("home", shared_server.host, "--unlock-delay-s",
                                             str(SHARED_UNLOCK_DELAY_S + 0.2)),
                              capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode == 0 and json.loads(done.stdout)["home_ok"], done.stdout + done.stderr
    return shared_server


class ArmMonitor:
    """A separate ur_rtde ``RTDEReceiveInterface`` on the controller, sampled every 2 ms in a
    thread: ``(monotonic s, |v_tcp| m/s, max |qd| rad/s, runtime state, protective stop,
    max |target qd| rad/s)``."""

    def __init__(self, host: str):
        import rtde_receive

        self.receive = rtde_receive.RTDEReceiveInterface(host)
        self.samples: list[tuple[float, float, float, int, bool]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        r = self.receive
        while not self._stop.wait(0.002):
            if not r.isConnected():  # ur_rtde gave up on a silent controller: its getters repeat the last state
                continue
            v, qd = r.getActualTCPSpeed(), r.getActualQd()
            self.samples.append((time.monotonic(), math.hypot(*v[:3]), max(abs(x) for x in qd),
                                 r.getRuntimeState(), r.isProtectiveStopped(),
                                 max(abs(x) for x in r.getTargetQd())))

    @staticmethod
    def moving(sample) -> bool:
        return sample[1] >= AT_REST_M_S or sample[2] >= AT_REST_RAD_S

    def moved_between(self, t0: float, t1: float) -> bool:
        return any(self.moving(s) for s in self.samples if t0 <= s[0] <= t1)

    def stopped_after(self, t0: float, t1: float | None = None) -> float:
        """Seconds from ``t0`` to the end of the arm's last motion before ``t1`` (0: it never
        moved after ``t0``); the arm must be seen at rest after it."""
        t1 = time.monotonic() if t1 is None else t1
        window = [s for s in self.samples if t0 <= s[0] <= t1]
        assert window and not self.moving(window[-1]), f"the arm still moves at the end of the window: {window[-1:]}"
        last = [s[0] for s in window if self.moving(s)]
        return (last[-1] - t0) if last else 0.0

    def commanded_stop_after(self, t0: float, t1: float | None = None) -> float:
        """Seconds from ``t0`` to the controller's commanded stop: its target joint speeds
        below the at-rest bound from then on, to ``t1`` (0: already so at ``t0``). The arm
        itself comes to rest a deceleration later (:meth:`stopped_after`)."""
        t1 = time.monotonic() if t1 is None else t1
        window = [s for s in self.samples if t0 <= s[0] <= t1]
        assert window and window[-1][5] < AT_REST_RAD_S, f"still commanded to move at the end: {window[-1:]}"
        moving = [s[0] for s in window if s[5] >= AT_REST_RAD_S]
        return (moving[-1] - t0) if moving else 0.0

    def at_rest(self) -> bool:
        r = self.receive
        return bool(np.linalg.norm(r.getActualTCPSpeed()[:3]) < AT_REST_M_S
                    and max(abs(x) for x in r.getActualQd()) < AT_REST_RAD_S)

    def program_stopped(self) -> bool:
        return self.receive.getRuntimeState() != ur.RUNTIME_STATE_PLAYING

    def close(self):
        self._stop.set()
        self._thread.join(1.0)
        self.receive.disconnect()


@pytest.fixture
def monitor():
    """``monitor(host)`` opens an :class:`ArmMonitor` (closed after the test)."""
    opened = []

    def open_(host: str) -> ArmMonitor:
        opened.append(ArmMonitor(host))
        return opened[-1]

    yield open_
    for m in opened:
        m.close()
