"""A recording session through the real ur_rtde client against the twin-server: the operator's
input (a scripted device: the only part replaced) drives the TCP, the episode lands in the set."""

import signal
import threading

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from reconvla_ur5.control.build import open_ur5
from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.tasks import load_task
from reconvla_ur5.policy.dataset import load_demos
from reconvla_ur5.robot.arm import RobotFault, make_arm
from reconvla_ur5.teleop import devices as ev
from reconvla_ur5.teleop.devices import DeviceState, ScriptedDevice
from reconvla_ur5.teleop.episode_store import EpisodeStore
from reconvla_ur5.teleop.session import RecordingSession

TASKS = ["red_container_near_blue_bin", "wipes_near_red_cup"]


def _session(cfg, store, script, mode="teleop"):
    backend, cameras = open_ur5(cfg)
    arm = make_arm(cfg, backend)
    session = RecordingSession(arm, cameras, store, [load_task(t) for t in TASKS], ScriptedDevice(script), mode=mode,
                               teleop=cfg.teleop, decision_dt_s=cfg.loop.decision_dt_s,
                               max_frame_age_s=cfg.loop.max_frame_age_s, log=lambda m: None)
    return session, arm, backend, cameras


def _close(arm, backend, cameras):
    assert arm.close() is None
    for cam in cameras.values():
        cam.stop()
    backend.disconnect()


def test_teleop_drives_the_twin_server_and_records_the_episode(cell, tmp_path):
    _, config, _ = cell
    cfg = load_config(config)
    store = EpisodeStore.open(tmp_path / "set", resume=False)
    forward = DeviceState([1, 0, 0, 0, 0, 0], True)
    script = [(0.0, DeviceState(events=(ev.NEXT_TASK, ev.RECORD))), (0.3, forward),
              (1.5, DeviceState()),                       # released: the arm must stop
              (2.5, DeviceState(events=(ev.GRIP,))), (3.2, DeviceState(events=(ev.RECORD,))),
              (3.4, DeviceState(events=(ev.RECORD,))), (3.6, DeviceState(events=(ev.DISCARD,))),  # a discarded one
              (3.8, DeviceState(events=(ev.QUIT,)))]
    session, arm, backend, cameras = _session(cfg, store, script)
    try:
        assert session.run() == "quit by the operator"
    finally:
        _close(arm, backend, cameras)
    assert store.close() == []
    status = session.status()
    assert status.saved_this_session == 1 and status.discarded == 1 and status.counts == {"wipes_near_red_cup": 1}

    demos = load_demos(store.root, 128)
    assert demos.tasks == [load_task("wipes_near_red_cup").instruction]
    n = len(demos)
    assert 22 <= n <= 34                                   # 3.2 s at 10 Hz (a busy host: fewer)
    x = demos.state[:, 0]
    speed = cfg.teleop.max_speed_m_s * session.ramp.speed_scale
    assert 0.7 * speed * 1.2 < x.max() - x[0] < 1.1 * speed * 1.2 + 0.01   # ~1.2 s forward
    assert np.ptp(demos.state[:, 1:3], axis=0).max() < 0.005              # only along x
    # Released: stopped within the ramp's distance, then still (the last second).
    settled = demos.state[-8:, :3]
    assert np.ptp(settled, axis=0).max() < 0.002
    # Each recorded action is what was sent from that frame's state; the TCP followed them.
    assert np.all(np.abs(demos.action[:, :3]) <= cfg.safety.max_step_m + 1e-6)
    target_x = x + demos.action[:, 0]                     # where each frame's command sent the TCP
    assert np.all(np.diff(target_x) >= -1e-4) and target_x.max() == pytest.approx(x.max(), abs=0.002)
    assert np.abs(demos.action[-8:, :6]).max() < 0.001    # at rest: the target is where the arm is
    assert demos.action[0, 6] == 0.0 and demos.action[-1, 6] == 1.0       # the gripper key, at the end
    ds = LeRobotDataset("local/set", root=store.root, video_backend="pyav")
    frame = ds[n // 2]
    assert frame["observation.images.scene"].shape == (3, 128, 128) and frame["task"] == demos.tasks[0]


def test_an_emergency_stop_drops_the_open_episode_and_keeps_the_saved(cell, tmp_path):
    _, config, server = cell
    cfg = load_config(config)
    store = EpisodeStore.open(tmp_path / "set", resume=False)
    left = DeviceState([0, 1, 0, 0, 0, 0], True)
    script = [(0.0, DeviceState(events=(ev.RECORD,))), (0.2, left), (0.8, DeviceState(events=(ev.RECORD,))),
              (1.0, DeviceState(events=(ev.RECORD,)))]   # a second episode, open when the button is pressed
    session, arm, backend, cameras = _session(cfg, store, script)
    pressed = threading.Timer(2.0, server.process.send_signal, (signal.SIGUSR1,))
    pressed.start()
    try:
        with pytest.raises(RobotFault, match="EMERGENCY_STOP|emergency"):
            session.run()
        assert not session.status().recording and session.status().discarded == 1
    finally:
        pressed.cancel()
        arm.close()
        for cam in cameras.values():
            cam.stop()
        backend.disconnect()
        server.process.send_signal(signal.SIGUSR2)
    assert store.close() == []
    ds = LeRobotDataset("local/set", root=store.root, video_backend="pyav")
    assert ds.num_episodes == 1 and 5 <= ds.num_frames <= 9

