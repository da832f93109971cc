"""DART noise injection of record-demos on the real twin: the executed action is perturbed,
the recorded one stays the expert's correction, and the clean set is unchanged."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reconvla_ur5.envs import tasks as T
from reconvla_ur5.twin.constants import HOME_Q_RAD
from reconvla_ur5.envs.demos import ExecutionNoise, NoiseProcess, run_expert_episode, start_pose

NOISY = ExecutionNoise(pos_std_m=0.008, yaw_std_rad=0.12, start_jitter_rad=0.15)


@pytest.fixture
def executed(env, monkeypatch):
    """The actions ``env.step`` executes, in order (the env's own path, only recorded)."""
    sent = []
    real_step = env.step

    def spy(action, robot=None, render=True):
        sent.append(np.array(action))
        return real_step(action, robot, render)

    monkeypatch.setattr(env, "step", spy)
    return sent


def offsets_of(noise: ExecutionNoise, action: np.ndarray, n: int = 4000) -> np.ndarray:
    proc = NoiseProcess(noise, np.random.default_rng(0))
    proc.level = 1.0
    out = []
    for _ in range(n):
        executed = proc.perturb(action)
        assert executed[6] == action[6]
        np.testing.assert_allclose(executed[:3] - action[:3], proc.offset[:3], atol=1e-7)
        # The executed rotation is the expert's turned about the base's z by the yaw offset.
        turn = Rotation.from_rotvec(executed[3:6]) * Rotation.from_rotvec(action[3:6]).inv()
        np.testing.assert_allclose(turn.as_rotvec(), [0, 0, proc.offset[3]], atol=1e-6)
        out.append(proc.offset.copy())
    return np.array(out)


def test_noise_process_is_bounded_correlated_and_leaves_the_grip_alone():
    action = np.array([0.01, -0.02, 0.005, 0.0, 0.0, 0.1, 1.0], np.float32)
    loud = ExecutionNoise(pos_std_m=0.02, yaw_std_rad=0.3)
    off = offsets_of(loud, action)
    assert np.linalg.norm(off[:, :3], axis=1).max() <= loud.pos_max_m + 1e-12
    assert np.abs(off[:, 3]).max() <= loud.yaw_max_rad + 1e-12
    assert (np.linalg.norm(off[:, :3], axis=1) > 0.99 * loud.pos_max_m).any()   # the bound is reached
    # Well inside the bounds: AR(1) with the stated coefficient and stationary std.
    quiet = ExecutionNoise(pos_std_m=0.002, yaw_std_rad=0.02, correlation=0.8)
    off = offsets_of(quiet, action)
    x = off[:, 0]
    assert 0.75 < np.corrcoef(x[:-1], x[1:])[0, 1] < 0.85
    assert 0.0017 < x.std() < 0.0023 and 0.017 < off[:, 3].std() < 0.023
    assert 0.4 < off[:, 2].std() / x.std() < 0.6   # z gets z_fraction (0.5) of it


def test_level_zero_and_no_noise_execute_the_expert_exactly():
    action = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)
    assert NoiseProcess(ExecutionNoise(), np.random.default_rng(0)).perturb(action) is action
    np.testing.assert_array_equal(start_pose(ExecutionNoise(), np.random.default_rng(0)), HOME_Q_RAD)


def test_perturbed_start_keeps_the_tool_pointing_down(env):
    for seed in range(5):
        q0 = start_pose(NOISY, np.random.default_rng(seed))
        assert np.abs(q0 - HOME_Q_RAD).max() > 0.01
        obs = env.reset("wipes_near_red_cup", "standard", seed, render=False, q0=q0)
        tool_z = Rotation.from_rotvec(obs.robot.tcp_pose_base[3:]).as_matrix()[:, 2]
        np.testing.assert_allclose(tool_z, [0, 0, -1], atol=1e-3)


def test_bad_noise_is_refused():
    for kwargs in ({"pos_std_m": -0.01}, {"yaw_std_rad": float("nan")}, {"correlation": 1.0},
                   {"pos_std_m": 0.5}):
        with pytest.raises(ValueError, match="noise"):
            ExecutionNoise(**kwargs)


def test_a_noisy_episode_records_the_experts_corrections(env, executed):
    task = T.load_task("wipes_near_red_cup")
    clean = run_expert_episode(env, task, "standard", seed=7, render=False)
    clean_executed = executed[:]
    executed.clear()
    noisy = run_expert_episode(env, task, "standard", seed=7, render=False, noise=NOISY)
    assert clean["noise"]["level"] == 0.0 and clean["noise"]["start_q_rad"] == [round(v, 6) for v in HOME_Q_RAD]
    assert 0.0 < noisy["noise"]["level"] <= 1.0 and noisy["noise"]["pos_std_m"] == 0.008
    # Clean: what ran is what was recorded.
    labels = np.array([f["action"] for f in clean["frames"]])
    np.testing.assert_array_equal(np.array(clean_executed), labels[:len(clean_executed)])
    # Noisy: what ran differs from the recorded label, the grip never.
    labels = np.array([f["action"] for f in noisy["frames"]])[:len(executed)]
    ex = np.array(executed)
    assert np.abs(ex[:, :3] - labels[:, :3]).max() > 1e-3
    np.testing.assert_array_equal(ex[:, 6], labels[:, 6])
    # The label is the correction back to the expert's path: state + label is the expert's
    # own smooth target sequence, while state + executed jumps with the noise.
    states = np.array([f["observation.state"] for f in noisy["frames"]])[:len(executed), :3]
    expert_path, executed_path = states + labels[:, :3], states + ex[:, :3]
    rough = lambda p: float(np.median(np.linalg.norm(np.diff(p, 2, axis=0), axis=1)))  # noqa: E731
    assert rough(expert_path) < 0.3 * rough(executed_path), (rough(expert_path), rough(executed_path))


def test_a_slipped_grasp_is_recorded_with_the_experts_regrasp(env, executed):
    task = T.load_task("wipes_near_red_cup")
    ep = run_expert_episode(env, task, "standard", seed=3, render=False, noise=ExecutionNoise(slip_fraction=1.0))
    assert ep["success"] and ep["regrasps"] == 1 and ep["noise"]["slip"] is True
    labels = np.array([f["action"] for f in ep["frames"]])
    ex = np.array(executed)
    forced = (ex[:, 6] == 0.0) & (labels[:len(ex), 6] == 1.0)
    assert forced.sum() >= 3                       # the fingers were opened under a closed label
    np.testing.assert_array_equal(ex[:, :6], labels[:len(ex), :6])   # no other change without noise
    # After the slip the expert opened, went back and closed again: two closing phases.
    closes = np.flatnonzero(np.diff(labels[:, 6]) > 0.5)
    assert len(closes) == 2
