"""``record-demos --robot ur5 --host 127.x --teleop keyboard`` against ``twin-server --gripper``:
the command as an operator runs it (keys on its stdin), a kill mid-episode, a resumed session,
and the set read by LeRobot and trained on by the compact policy."""

import json
import signal

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from support.arm_demos import TASK

from reconvla_ur5.envs.tasks import load_task
from reconvla_ur5.jobs import record_demos
from reconvla_ur5.jobs.train_policy import main as train_main
from reconvla_ur5.policy.compact import CompactFlowPolicy
from reconvla_ur5.policy.dataset import demo_features, load_demos

TINY = ["--steps", "6", "--batch-size", "8", "--width", "32", "--expert-layers", "1", "--image-size", "32",
        "--holdout", "0.5", "--val-every", "3", "--eval-frames", "4", "--eval-k", "2", "--warmup-steps", "2"]


def test_a_killed_recorder_keeps_every_saved_episode(arm_demos):
    assert arm_demos.killed_rc == -signal.SIGKILL
    assert arm_demos.after_kill == 1                      # the saved one, readable; the open one gone
    assert arm_demos.resumed_rc == 0, "\n".join(arm_demos.lines[-20:])
    summary = json.loads((arm_demos.root / "summary.json").read_text())
    assert [e["dataset_episode_index"] for e in summary["episodes"]] == [0, 1]
    assert {e["mode"] for e in summary["episodes"]} == {"teleop:keyboard"}


def test_the_recorded_set_has_the_twin_demonstrations_features(arm_demos):
    ds = LeRobotDataset(f"local/{arm_demos.root.name}", root=arm_demos.root, video_backend="pyav")
    assert ds.num_episodes == 2 and ds.fps == 10
    for key, spec in demo_features().items():
        assert ds.features[key]["shape"] == tuple(spec["shape"]) and ds.features[key]["dtype"] == spec["dtype"]
    demos = load_demos(arm_demos.root, 64)
    assert demos.tasks == [load_task(TASK).instruction]
    first = demos.episode_index == demos.episode_index[0]
    # Episode 0 drove +x (w), episode 1 -y (d): each moved the TCP along its key, a few cm.
    dx = demos.state[first][-1, :3] - demos.state[first][0, :3]
    dy = demos.state[~first][-1, :3] - demos.state[~first][0, :3]
    assert dx[0] > 0.02 and abs(dx[1]) < 0.01 and dy[1] < -0.02 and abs(dy[0]) < 0.01
    # The space key closed the gripper before the end of each episode.
    assert demos.action[first][-1, 6] == 1.0 and demos.action[first][0, 6] == 0.0
    assert np.all(np.isfinite(demos.state)) and np.all(np.isfinite(demos.action))


def test_the_compact_policy_trains_on_the_arm_set(arm_demos, tmp_path):
    out = tmp_path / "ckpt"
    assert train_main(["--dataset", str(arm_demos.root), "--out", str(out), "--seed", "0", *TINY]) == 0
    policy = CompactFlowPolicy.from_checkpoint(out)
    assert policy.latent_dim == 32


def test_bad_input_is_one_line(tmp_path, capsys):
    (tmp_path / "taken").mkdir()
    assert record_demos.main(["--robot", "ur5", "--task", TASK, "--out", str(tmp_path / "taken"),
                              "--host", "127.0.0.1"]) == 2
    assert "not a set recorded on an arm" in capsys.readouterr().err
    assert record_demos.main(["--robot", "ur5", "--task", TASK, "--out", str(tmp_path / "x"),
                              "--config", "configs/sim.toml"]) == 2
    assert "needs a ur5 cell's config" in capsys.readouterr().err
    # Nothing listens on this address: the controller is unreachable, one line, nothing written.
    assert record_demos.main(["--robot", "ur5", "--task", TASK, "--out", str(tmp_path / "y"),
                              "--host", "127.0.0.254"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("record-demos:") and not (tmp_path / "y").exists()
