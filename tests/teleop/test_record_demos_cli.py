"""``record-demos --robot ur5 --host 127.x --teleop keyboard`` against ``twin-server --gripper``:
the command as an operator runs it (keys on its stdin), a kill mid-episode, a resumed session,
and the set read by LeRobot and trained on by the compact policy."""

import json
import signal

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from support.arm_demos import TASK
from support.cells import ur5_config

from reconvla_ur5.cli import main as cli_main
from reconvla_ur5.envs.tasks import load_task
from reconvla_ur5.jobs import record_demos
from reconvla_ur5.jobs.train_policy import main as train_main
from reconvla_ur5.policy.compact import CompactFlowPolicy
from reconvla_ur5.policy.dataset import demo_features, load_demos
from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD

TINY = ["--steps", "6", "--batch-size", "8", "--width", "32", "--expert-layers", "1", "--image-size", "32",
        "--holdout", "0.5", "--val-every", "3", "--eval-frames", "4", "--eval-k", "2", "--warmup-steps", "2"]


def test_a_killed_or_interrupted_recorder_keeps_every_saved_episode(arm_demos):
    assert arm_demos.killed_rc == -signal.SIGKILL
    assert arm_demos.after_kill == 1                      # the saved one, readable; the open one gone
    assert arm_demos.children and arm_demos.lingering == []   # its save worker ended with it
    assert arm_demos.resumed_rc == 128 + signal.SIGINT, "\n".join(arm_demos.lines[-20:])
    assert any("episode dropped" in line and "SIGINT" in line for line in arm_demos.lines)
    summary = json.loads((arm_demos.root / "summary.json").read_text())
    assert [e["dataset_episode_index"] for e in summary["episodes"]] == [0, 1, 2, 3]
    assert {e["mode"] for e in summary["episodes"]} == {"teleop:keyboard"}


def test_the_recorded_set_has_the_twin_demonstrations_features(arm_demos):
    ds = LeRobotDataset(f"local/{arm_demos.root.name}", root=arm_demos.root, video_backend="pyav")
    assert ds.num_episodes == 4 and ds.fps == 10
    for key, spec in demo_features().items():
        assert ds.features[key]["shape"] == tuple(spec["shape"]) and ds.features[key]["dtype"] == spec["dtype"]
    demos = load_demos(arm_demos.root, 64)
    assert demos.tasks == [load_task(TASK).instruction]
    first = demos.episode_index == 0
    # Episodes drove +x (w), -y (d), -x (s), +y (a): each along its key, a few cm.
    moved = [demos.state[demos.episode_index == e][-1, :3] - demos.state[demos.episode_index == e][0, :3]
             for e in range(4)]
    assert moved[0][0] > 0.02 and moved[1][1] < -0.02 and moved[2][0] < -0.02 and moved[3][1] > 0.02
    assert max(abs(moved[0][1]), abs(moved[1][0]), abs(moved[2][1]), abs(moved[3][0])) < 0.01
    # The space key closed the gripper before the end of each episode.
    assert demos.action[first][-1, 6] == 1.0 and demos.action[first][0, 6] == 0.0
    assert np.all(np.isfinite(demos.state)) and np.all(np.isfinite(demos.action))


def test_train_and_calibrate_on_the_arm_set(arm_demos, tmp_path):
    """The set trains the compact policy, and ``calibrate cqr`` / ``calibrate smd`` read it as an
    independently recorded calibration set of a real cell (docs/calibration-guide.md)."""
    ckpt = tmp_path / "ckpt"
    assert train_main(["--dataset", str(arm_demos.root), "--out", str(ckpt), "--seed", "0", *TINY]) == 0
    assert CompactFlowPolicy.from_checkpoint(ckpt).latent_dim == 32
    assert cli_main(["calibrate", "cqr", "--dataset", str(arm_demos.root), "--policy", str(ckpt),
                     "--out", str(tmp_path / "cqr"), "--seeds", "2", "--split", "0.5,0.25,0.25", "--val-fraction", "0.5", "--epochs", "2",
                     "--quiet"]) == 0
    cqr = CQR.load(tmp_path / "cqr")
    assert cqr.feature_width == 32 + 7 and np.isfinite(cqr.offset) and cqr.n_cal > 0
    assert cli_main(["calibrate", "smd", "--dataset", str(arm_demos.root), "--holdout", "0.25",
                     "--out", str(tmp_path / "smd")]) == 0
    smd = SMD.load(tmp_path / "smd")
    assert smd.width == 8 and smd.threshold > 0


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
    # A cell deciding at 5 Hz would write 10 fps timestamps on 5 Hz frames: refused before anything.
    slow = tmp_path / "slow.toml"
    slow.write_text(ur5_config(loop="max_frame_age_s = 2.0\ndecision_dt_s = 0.2\n"))
    assert record_demos.main(["--robot", "ur5", "--task", TASK, "--out", str(tmp_path / "z"),
                              "--config", str(slow)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "decision_dt_s is 0.2 s; a demonstration set is recorded at 10 fps" in err[0]
    assert not (tmp_path / "z").exists()
