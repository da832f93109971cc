"""The loop end to end through the unmodified ur_rtde backend: ``reconvla-ur5 run --robot ur5
--host 127.0.0.2`` against the twin-server (the RTDE engineer's), cameras from video files
written here, the twin's gripper on the server's URCap socket (127.0.0.2:63352)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from support.cells import ur5_config
from support.twin_server import start_twin_server
from support.video import write_video

from reconvla_ur5.jobs import run
from reconvla_ur5.policy.compact import CompactFlowConfig, CompactFlowPolicy
from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD

HOST = "127.0.0.2"


@pytest.fixture
def artifacts(tmp_path):
    torch.manual_seed(0)
    policy = CompactFlowPolicy(CompactFlowConfig(image_size=32, conv_channels=(8, 16), chunk_size=4, width=32,
                                                 expert_layers=1, heads=2, num_steps=3))
    # Small actions: identity normalisation would ask for metres per step.
    policy.normalizer.action_std.fill_(0.004)
    policy.normalizer.action_mean[6] = 0.8  # ask for a closed gripper (the policy snaps grip to 0 / 1)
    policy.save(tmp_path / "ckpt")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 39)).astype(np.float32)
    d = np.abs(x[:, -7:-1]).sum(axis=1) * 0.01
    CQR(max_epochs=2, hidden=(8,)).fit(x[:400], d[:400]).calibrate(x[400:], d[400:]).save(tmp_path / "cqr")
    # SMD around the home state, wide enough that a short episode never halts.
    home = np.array([0.45, 0.0, 0.30, np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0, 0.0])
    smd = SMD.fit(home + rng.normal(0, [0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05, 0.3], size=(500, 8)))
    smd.threshold = 50.0
    smd.save(tmp_path / "smd")
    for cam in ("scene", "wrist"):
        write_video(tmp_path / f"{cam}.avi", n_frames=20, size=(64, 64), fps=30.0)
    config = ur5_config(host=HOST, servo="controller_watchdog_hz = 0.5\n",
                        extra='[kinematics]\nbase_frame = "base"\ntcp_offset = [0.0, 0.0, 0.145, 0.0, 0.0, 0.0]\n',
                        loop="max_frame_age_s = 2.0\ndecision_timeout_s = 5.0\n")
    (tmp_path / "ur5-loopback.toml").write_text(config)
    return tmp_path


def test_run_through_ur_rtde_against_the_twin_server(artifacts, capsys):
    out = artifacts / "out"
    with start_twin_server(HOST, series="cb", extra_args=("--gripper",)) as server:
        rc = run.main(["--config", str(artifacts / "ur5-loopback.toml"), "--robot", "ur5", "--host", HOST,
                       "--max-steps", "6", "--out", str(out), "--quiet"])
        assert rc == 0, capsys.readouterr().err + "\n".join(server.output)
    summary = json.loads((out / "summary.json").read_text())
    ep = summary["episodes"][0]
    assert summary["robot"] == "ur5" and ep["steps"] == 6 and ep["success"] is None
    assert ep["end_reason"] == "max_steps" and not ep["protective_stop"] and not ep["halted_by_smd"]
    steps = [json.loads(line) for line in (Path(ep["episode_dir"]) / "steps.jsonl").read_text().splitlines()]
    assert len(steps) == 6 and all(s["event"] is None and len(s["cqr_bounds"]) == 3 for s in steps)
    # the controller's clock moved by the streamed periods, and the arm followed the commands
    assert steps[-1]["reported"]["timestamp_s"] > steps[0]["robot_time_s"] + 0.4
    sent = np.array(steps[-2]["command"]["target_pose"][:3])
    reported = np.array(steps[-1]["reported"]["tcp_pose_base"][:3])
    assert np.linalg.norm(sent - reported) < 0.02
    assert all(s["frame_age_s"]["scene"] < 2.0 for s in steps)
    # the grip went over the URCap socket to the twin's fingers and came back closing
    assert steps[0]["command"]["grip_command"] == 255
    assert steps[0]["reported"]["grip"] < steps[-1]["reported"]["grip"] and steps[-1]["reported"]["grip"] > 0.2
