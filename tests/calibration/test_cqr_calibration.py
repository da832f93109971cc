"""`calibrate cqr`: D_τ's shapes and episode split, the command end to end with coverage
recomputed independently, and bad input that must write nothing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from reconvla_ur5.calibration import cqr as cqr_cal
from reconvla_ur5.calibration.cqr import demo_steps
from reconvla_ur5.conventions import CAMERAS
from reconvla_ur5.jobs.calibrate import main
from reconvla_ur5.policy.compact import CompactFlowPolicy
from reconvla_ur5.policy.dataset import load_demos
from reconvla_ur5.policy.protocol import Observation
from reconvla_ur5.reliability.cqr import CQR

SEEDS = 4


def _d_tau(demos_dir, policy, seed=0):
    frames = load_demos(demos_dir, policy.config.image_size, CAMERAS)
    return frames, cqr_cal.build_d_tau(policy, demo_steps(frames, CAMERAS, 1, None),
                                       n_seeds=SEEDS, seed=seed)


def _cqr_args(demos_dir, policy_dir, out, *extra):
    return ["cqr", "--dataset", str(demos_dir), "--policy", str(policy_dir), "--out", str(out),
            "--seeds", str(SEEDS), "--split", "0.5,0.25,0.25", "--val-fraction", "0.2",
            "--epochs", "5", *extra]


def _wilson(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


def test_d_tau_shapes_rows_and_episode_split(demos, policy_dir):
    demos_dir, _ = demos
    policy = CompactFlowPolicy.from_checkpoint(policy_dir)
    frames, d = _d_tau(demos_dir, policy)
    n_frames = len(frames)
    L = policy.latent_dim
    assert d.latents.shape == (n_frames * SEEDS, L)
    assert d.actions.shape == d.actions_gt.shape == (n_frames * SEEDS, 7)
    assert d.features().shape == (n_frames * SEEDS, L + 7)
    assert np.array_equal(d.seeds, np.tile(np.arange(SEEDS), n_frames))
    # a_gt is the recorded action of the same frame, repeated for each noise draw
    assert np.array_equal(d.actions_gt, np.repeat(frames.action, SEEDS, axis=0))
    assert np.array_equal(d.episodes, np.repeat(frames.episode_index, SEEDS))
    assert np.array_equal(d.observations, np.repeat(np.arange(n_frames), SEEDS))
    # One row reproduced from its frame's generator: z_a and â of the first chunk action
    i = 7  # frame 7 of the dataset
    obs = next(s.observation for s in demo_steps(frames, CAMERAS, 1, None)
               if (s.episode, s.frame) == (frames.episode_index[i], frames.frame_index[i]))
    c = policy.sample(obs, SEEDS, cqr_cal.frame_generator(0, frames.episode_index[i],
                                                          frames.frame_index[i]))
    rows = slice(i * SEEDS, (i + 1) * SEEDS)
    np.testing.assert_array_equal(d.latents[rows], c.latents[:, 0])
    np.testing.assert_array_equal(d.actions[rows], c.actions[:, 0])
    # DIS target: ||â[:6] − a_gt[:6]||
    np.testing.assert_allclose(d.target("dis"),
                               np.linalg.norm(d.actions[:, :6] - d.actions_gt[:, :6], axis=1),
                               rtol=1e-6)

    splits = cqr_cal.split_d_tau(d, (0.5, 0.25, 0.25), seed=3)
    eps = [set(d.episodes[idx].tolist()) for _, idx in splits.items()]
    assert [len(e) for e in eps] == [6, 3, 3]
    assert not (eps[0] & eps[1] or eps[0] & eps[2] or eps[1] & eps[2])
    all_rows = np.sort(np.concatenate([idx for _, idx in splits.items()]))
    assert np.array_equal(all_rows, np.arange(d.n))


def test_cqr_command_writes_loadable_artifact_with_consistent_report(demos, policy_dir,
                                                                       tmp_path):
    demos_dir, _ = demos
    out = tmp_path / "cqr"
    assert main(_cqr_args(demos_dir, policy_dir, out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["coverage.json", "coverage.md",
                                                     "cqr.json", "cqr.safetensors"]
    model = CQR.load(out)
    report = json.loads((out / "coverage.json").read_text())
    assert report["model"]["offset"] == pytest.approx(model.offset)
    assert model.feature_width == 16 + 7

    # Rebuild D_τ independently (same seed → same draws) and recompute everything.
    policy = CompactFlowPolicy.from_checkpoint(policy_dir)
    _, d = _d_tau(demos_dir, policy)
    x = np.concatenate([d.latents, d.actions], axis=1)
    err = np.linalg.norm(d.actions[:, :6] - d.actions_gt[:, :6], axis=1)
    split_eps = report["split_episodes"]
    assert set(map(len, split_eps.values())) <= {3, 6}
    assert not set(split_eps["test"]) & set(split_eps["calibration"])
    assert not set(split_eps["test"]) & set(split_eps["train"])

    cal = np.isin(d.episodes, split_eps["calibration"])
    s = np.sort(err[cal] - model.predict_raw(x[cal]))
    k = math.ceil((cal.sum() + 1) * 0.9)
    assert model.offset == pytest.approx(s[k - 1], rel=1e-6)

    test = np.isin(d.episodes, split_eps["test"])
    bound = model.predict_raw(x[test]) + model.offset
    covered = int((err[test] <= bound).sum())
    t = report["splits"]["test"]
    assert t["rows"] == int(test.sum()) == 3 * 5 * SEEDS
    assert t["episodes"] == 3 and t["observations"] == 15
    assert t["covered_rows"] == covered
    assert t["coverage"] == pytest.approx(covered / test.sum())
    assert t["coverage_wilson95"] == pytest.approx(_wilson(covered, int(test.sum())))
    assert t["mean_bound"] == pytest.approx(bound.mean(), rel=1e-6)
    assert t["mean_target"] == pytest.approx(err[test].mean(), rel=1e-6)
    assert report["splits"]["calibration"]["coverage"] >= 0.9  # conformal by construction
    assert report["d_tau"]["rows"] == d.n and report["model"]["n_cal"] == int(cal.sum())
    assert "reconvla-ur5 calibrate cqr --dataset" in (out / "coverage.md").read_text()


def test_cqr_refuses_an_artifact_of_another_latent_width(demos, policy_dir, make_policy,
                                                         tmp_path, capsys):
    demos_dir, _ = demos
    out = tmp_path / "cqr"
    assert main(_cqr_args(demos_dir, policy_dir, out)) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    wider = tmp_path / "wider"
    make_policy(width=24).save(wider)
    capsys.readouterr()
    assert main(_cqr_args(demos_dir, wider, out)) == 2
    err = capsys.readouterr().err
    assert "feature_width 23" in err and "latent_dim 24" in err and err.count("\n") == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize("missing", ["action", "observation.images.wrist"])
def test_cqr_dataset_missing_a_feature_writes_nothing(make_demos, policy_dir, tmp_path, capsys,
                                                      missing):
    bad, _ = make_demos(tmp_path / "bad", episodes=2, length=2, drop=(missing,))
    out = tmp_path / "cqr"
    assert main(_cqr_args(bad, policy_dir, out)) == 2
    err = capsys.readouterr().err
    assert missing in err and "info.json" in err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad"]


def test_cqr_closed_loop_on_the_twin(policy_dir, tmp_path):
    """6 scenes of one task, 1 rollout each, 4 decisions: the policy acts, the expert labels."""
    from reconvla_ur5.envs.tasks import demonstrated_task_names

    task = demonstrated_task_names()[0]
    out = tmp_path / "cqr"
    assert main(["cqr", "--closed-loop", "--policy", str(policy_dir), "--out", str(out),
                 "--tasks", task, "--episodes", "6", "--seeds", "1", "--max-steps", "4",
                 "--alpha", "0.25", "--split", "0.5,0.25,0.25", "--val-fraction", "0.34",
                 "--epochs", "3"]) == 0
    report = json.loads((out / "coverage.json").read_text())
    rollouts = report["source"]["rollouts"]
    assert [r["layout_seed"] for r in rollouts] == list(range(1000, 1006))
    assert all(r["task"] == task and 1 <= r["steps"] <= 4 for r in rollouts)
    rows = sum(r["steps"] for r in rollouts)
    assert report["d_tau"]["rows"] == report["d_tau"]["observations"] == rows
    groups = [set(v) for v in report["split_episodes"].values()]
    assert sum(map(len, groups)) == 6 and len(set.union(*groups)) == 6
    assert sum(report["splits"][n]["rows"] for n in ("train", "calibration", "test")) == rows
    assert CQR.load(out).feature_width == 16 + 7


def test_closed_loop_rows_replay_on_the_twin(make_policy):
    """Each row's a_gt is the expert's action at the state the policy's own actions reached:
    replaying the recorded â on a fresh twin (deterministic) gives the same labels."""
    from reconvla_ur5.calibration.closed_loop import collect_closed_loop
    from reconvla_ur5.conventions import action_from_target
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.envs.task_env import TaskEnv
    from reconvla_ur5.envs.expert import ScriptedExpert
    from reconvla_ur5.envs.tasks import demonstrated_task_names, load_task

    policy = make_policy()
    name = demonstrated_task_names()[0]
    d, rollouts = collect_closed_loop(policy, [name], "standard", 1, 1, layout_seed=7, seed=2,
                                      max_steps=3)
    assert d.n == rollouts[0]["steps"] == 3 and d.latents.shape == (3, policy.latent_dim)
    env = TaskEnv(load_config())
    try:
        task = load_task(name)
        obs = env.reset(task, "standard", 7)
        expert = ScriptedExpert(task)
        expert.reset(env.privileged_state(obs.robot))
        gen = cqr_cal.frame_generator(2, 0, 0)
        for t in range(3):
            target, grip = expert.act(env.privileged_state(obs.robot))
            np.testing.assert_allclose(
                d.actions_gt[t], action_from_target(obs.robot.tcp_pose_base, target, grip),
                atol=1e-6)
            c = policy.sample(Observation(obs.images, obs.state, env.instruction), 1, gen)
            np.testing.assert_array_equal(d.actions[t], c.actions[0, 0])
            obs = env.step(d.actions[t], obs.robot)
    finally:
        env.close()
