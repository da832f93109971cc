"""record-demos end to end (one short episode) and its refusals of bad arguments."""

import json

import numpy as np
import pytest

from reconvla_ur5.envs import demos
from reconvla_ur5.jobs import record_demos
from reconvla_ur5.envs.tasks import load_task


def test_writes_a_readable_dataset_and_summary(tmp_path, capsys, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    real = demos.run_expert_episode

    def second_seed_fails(env, task, condition, seed, render=True, noise=demos.ExecutionNoise()):
        ep = real(env, task, condition, seed, render=render if seed == 3 else False, noise=noise)
        if seed == 4:   # a failed episode must be listed but kept out of the dataset
            ep.update(success=False, reason="forced failure")
        return ep

    monkeypatch.setattr(demos, "run_expert_episode", second_seed_fails)
    out = tmp_path / "demos"
    rc = record_demos.main(["--task", "tissue_box_farther_from_orange_cup", "--episodes", "2", "--seed", "3",
                            "--out", str(out)])
    assert rc == 0
    assert not (tmp_path / "demos.partial").exists()
    summary = json.loads((out / "summary.json").read_text())
    ep, failed = summary["episodes"]
    assert ep["task"] == "tissue_box_farther_from_orange_cup" and ep["condition"] == "standard"
    assert ep["seed"] == 3 and ep["success"] and ep["recorded"] and ep["dataset_episode_index"] == 0
    assert ep["mode"] == "expert" and ep["halted_by_smd"] is False and ep["protective_stop"] is False
    assert failed["seed"] == 4 and not failed["success"] and not failed["recorded"]
    assert failed["dataset_episode_index"] is None and failed["reason"] == "forced failure"
    assert summary["tasks"]["tissue_box_farther_from_orange_cup"]["success_rate"] == 0.5
    assert summary["recorded_episodes"] == 1 and summary["recorded_frames"] == ep["steps"]

    ds = LeRobotDataset("local/demos", root=out, video_backend="pyav")
    assert ds.meta.fps == 10 and ds.num_episodes == 1 and len(ds) == ep["steps"]
    item = ds[len(ds) // 2]
    assert item["observation.images.scene"].shape == (3, 128, 128)
    assert item["observation.images.wrist"].shape == (3, 128, 128)
    assert item["observation.state"].shape == (8,) and item["action"].shape == (7,)
    assert item["task"] == load_task("tissue_box_farther_from_orange_cup").instruction
    assert float(item["observation.state"][6]) >= -1 and abs(float(np.linalg.norm(item["observation.state"][3:7])) - 1) < 1e-4
    # Images are the twin's frames, not blank.
    assert float(item["observation.images.scene"].std()) > 0.05

    # A second run into the same folder is refused unless asked to overwrite.
    assert record_demos.main(["--task", "tissue_box_farther_from_orange_cup", "--episodes", "1",
                              "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--task", "nope"], "unknown task 'nope'; valid: all, "),
    (["--task", "wipes_near_red_cup_edge"], "has no expert"),
    (["--task", "all", "--condition", "fog"], "unknown condition 'fog'; valid: standard, lighting, camera, clutter"),
    (["--task", "all", "--episodes", "0"], "--episodes: expected a positive integer"),
])
def test_bad_arguments_get_one_clear_line(tmp_path, capsys, argv, message):
    args = {"--episodes": "1", "--out": str(tmp_path / "x")}
    for i in range(0, len(argv), 2):
        args[argv[i]] = argv[i + 1]
    flat = [v for kv in args.items() for v in kv]
    assert record_demos.main(flat) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_refuses_to_replace_a_folder_it_did_not_write(tmp_path, capsys):
    (tmp_path / "mine").mkdir()
    assert record_demos.main(["--task", "all", "--episodes", "1", "--out", str(tmp_path / "mine"), "--overwrite"]) == 2
    assert "not an output of record-demos" in capsys.readouterr().err
