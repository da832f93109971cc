"""The scripted expert on the real twin: a seed per task succeeds, and runs are deterministic."""

import numpy as np
import pytest

from reconvla_ur5.conventions import action_from_target
from reconvla_ur5.envs import tasks as T
from reconvla_ur5.envs.expert import ScriptedExpert, yaw_of
from reconvla_ur5.envs.demos import run_expert_episode


@pytest.mark.parametrize("name", T.demonstrated_task_names())
def test_expert_succeeds_and_moves_smoothly(env, name):
    task = T.load_task(name)
    ep = run_expert_episode(env, task, "standard", seed=11, render=False)
    assert ep["success"], ep["reason"]
    assert ep["steps"] < task.max_steps and not ep["protective_stop"] and ep["clamped_steps"] == 0
    actions = np.array([f["action"] for f in ep["frames"]])
    assert np.isfinite(actions).all()
    # Smooth: the commanded step changes by at most a few millimetres per decision.
    jerk = np.linalg.norm(np.diff(actions[:, :3], axis=0), axis=1)
    assert jerk.max() < 0.02, jerk.max()
    assert set(np.unique(actions[:, 6])) == {0.0, 1.0}        # grip: open, then closed, then open
    states = np.array([f["observation.state"] for f in ep["frames"]])
    assert np.all(np.linalg.norm(np.diff(states[:, 3:7], axis=0), axis=1) < 0.1)   # no quaternion flips


def test_same_seed_same_layout_and_trajectory(env):
    runs = []
    for _ in range(2):
        obs = env.reset("red_container_near_blue_bin", "standard", seed=5, render=False)
        poses0 = env.object_poses()
        expert = ScriptedExpert(env.task)
        expert.reset(env.privileged_state(obs.robot))
        actions = []
        for _ in range(35):
            target, grip = expert.act(env.privileged_state(obs.robot))
            actions.append(action_from_target(obs.robot.tcp_pose_base, target, grip))
            obs = env.step(actions[-1], obs.robot, render=False)
        runs.append((poses0, np.array(actions), obs.state, env.object_poses()))
    (p0, a0, s0, f0), (p1, a1, s1, f1) = runs
    for name in p0:
        np.testing.assert_array_equal(p0[name][0], p1[name][0])
    np.testing.assert_array_equal(a0, a1)
    np.testing.assert_array_equal(s0, s1)
    for name in f0:
        np.testing.assert_array_equal(f0[name][0], f1[name][0])
    other = env.reset("red_container_near_blue_bin", "standard", seed=6, render=False)
    assert not np.allclose(env.object_poses()["red_container"][0], p0["red_container"][0])
    assert other.state.shape == (8,)


def test_expert_turns_the_fingers_across_a_box(env):
    obs = env.reset("tissue_box_farther_from_orange_cup", "standard", seed=2, render=False)
    expert = ScriptedExpert(env.task)
    expert.reset(env.privileged_state(obs.robot))
    while expert.phase in ("approach", "descend"):
        target, grip = expert.act(env.privileged_state(obs.robot))
        obs = env.step(action_from_target(obs.robot.tcp_pose_base, target, grip), obs.robot, render=False)
    _, quat = env.object_poses()["tissue_box"]
    w, x, y, z = quat
    box_long_axis = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)])
    heading = yaw_of(obs.robot.tcp_pose_base[3:])
    closing = np.array([np.cos(heading), np.sin(heading)])
    assert abs(np.dot(closing, box_long_axis)) < 0.05     # closing across the box, not along it


def test_the_edge_variant_has_no_expert():
    with pytest.raises(ValueError, match="not demonstrable"):
        ScriptedExpert(T.load_task("wipes_near_red_cup_edge"))
