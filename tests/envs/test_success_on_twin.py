"""The full success predicate on the real twin: the expert's demonstration passes it only once
the object is released and at rest; a push or a table contact is a collision; and the control
loop (``run_twin_episode``) ends an episode on it and says which rule failed."""

import numpy as np
import pytest

from reconvla_ur5.control.config import load_config
from reconvla_ur5.control.episode import run_twin_episode
from reconvla_ur5.conventions import action_from_target
from reconvla_ur5.envs import tasks as T
from reconvla_ur5.envs.expert import ScriptedExpert, pose_from, yaw_of
from reconvla_ur5.envs.task_env import TaskEnv
from reconvla_ur5.policy.protocol import Candidates


def expert_step(env, expert, obs):
    target, grip = expert.act(env.privileged_state(obs.robot))
    return env.step(action_from_target(obs.robot.tcp_pose_base, target, grip), obs.robot, render=False)


@pytest.mark.parametrize("name", T.demonstrated_task_names())
def test_held_at_the_goal_is_no_success_the_finished_demonstration_is(env, name):
    obs = env.reset(name, "standard", seed=11, render=False)
    expert = ScriptedExpert(env.task)
    expert.reset(env.privileged_state(obs.robot))
    poses_held_at = None   # the first decision where the poses alone satisfied the old predicate
    while expert.phase != "release":
        obs = expert_step(env, expert, obs)
        if poses_held_at is None and T.evaluate(env.task, env.initial_poses, env.object_poses()).success:
            poses_held_at = env.step_index
        assert not env.success(), (expert.phase, env.outcome())
    # At the goal, a few millimetres above the table, still in the closed gripper.
    assert poses_held_at is not None
    out = env.outcome()
    assert not out.success and out.reason.startswith(f"not released: the robot presses on {env.task.moved}")
    assert out.metrics["moved_contact_force_n"] > 50.0
    while not expert.done:
        obs = expert_step(env, expert, obs)
    out = env.outcome()
    assert out.success, out.failures
    # With margin (the thresholds are the task's SuccessParams; figures in docs/conventions.md).
    s, m = env.task.success, out.metrics
    assert m["collision_peak_force_n"] < 0.5 * s.collision_min_force_n
    assert m["displaced_max_m"] < 0.1 * s.disturbed_max_m
    assert m["moved_speed_mps"] < 0.2 * s.rest_max_speed_mps
    assert m["moved_angular_speed_radps"] < 0.2 * s.rest_max_angular_speed_radps
    assert m["moved_contact_force_n"] == 0.0 and m["protective_stop"] == 0.0


def move_tcp(env, obs, pos, yaw, step_m=0.02, grip=0.0):
    """Straight TCP steps of ``step_m`` to ``pos`` (gripper down, heading ``yaw``)."""
    pos = np.asarray(pos, float)
    while True:
        here = np.asarray(obs.robot.tcp_pose_base[:3])
        d = pos - here
        n = float(np.linalg.norm(d))
        nxt = pos if n <= step_m else here + step_m * d / n
        obs = env.step(action_from_target(obs.robot.tcp_pose_base, pose_from(nxt, yaw), grip), obs.robot,
                       render=False)
        if n <= step_m:
            return obs


def test_sweeping_the_gripper_through_the_reference_is_a_collision(env):
    obs = env.reset("wipes_near_red_cup", "standard", seed=0, render=False)
    yaw = yaw_of(obs.robot.tcp_pose_base[3:])
    cup = env.object_poses()["red_cup"][0]
    wipes = env.object_poses()["wipes_bottle"][0]
    away = (cup - wipes)[:2] / np.linalg.norm((cup - wipes)[:2])
    side = np.array([-away[1], away[0]])   # sweep across the cup, not towards the wipes
    start, end = cup[:2] - 0.12 * side, cup[:2] + 0.06 * side
    obs = move_tcp(env, obs, [*start, 0.15], yaw, 0.04)
    obs = move_tcp(env, obs, [*start, 0.04], yaw)
    assert env.twin.robot_contacts() == {}
    move_tcp(env, obs, [*end, 0.04], yaw)
    _, peak, part = env.twin.robot_contacts()["red_cup"]
    assert peak >= env.task.success.collision_min_force_n
    out = env.outcome()
    assert not out.success and out.reason.startswith(f"collision: {part} touched red_cup with")
    assert not env.success()


def test_fingertips_on_the_table_are_a_collision():
    """Observe mode lets the fingertips below the 5 mm floor of the safety layer: 2 mm into the
    table top is no protective stop, but a collision."""
    env = TaskEnv(load_config().replace("safety", mode="observe"))
    try:
        obs = env.reset("yellow_box_between_cubes", "standard", seed=0, render=False)
        yaw = yaw_of(obs.robot.tcp_pose_base[3:])
        obs = move_tcp(env, obs, [0.35, 0.0, 0.05], yaw, 0.04)
        for _ in range(3):
            obs = move_tcp(env, obs, [0.35, 0.0, -0.002], yaw, 0.01)
        out = env.outcome()
        assert env.twin.controller.protective_stop_reason == ""
        assert out.reason.startswith("collision: gripper touched table with"), out.failures
    finally:
        env.close()


# ------------------------------------------------------------------ through the control loop

class ScriptedPolicy:
    """The privileged expert as a policy (one action per chunk, K copies); ``stuck_at`` names
    the phase from which it only holds the arm where it is, gripper closed; ``target`` replaces
    the expert by a straight move to that TCP pose."""

    chunk_size, latent_dim = 1, 4

    def __init__(self, env, stuck_at=None, target=None):
        self.env, self.stuck_at, self.target = env, stuck_at, target

    def reset(self):
        self.expert = None

    def sample(self, observation, k, generator):
        env = self.env
        robot = env.arm.read()
        if self.target is not None:   # 2 cm a decision straight towards a fixed pose
            here = np.asarray(robot.tcp_pose_base, float)
            d = self.target[:3] - here[:3]
            target, grip = np.concatenate([here[:3] + d * min(1.0, 0.02 / max(np.linalg.norm(d), 1e-9)),
                                           self.target[3:]]), 0.0
        else:
            if self.expert is None:
                self.expert = ScriptedExpert(env.task)
                self.expert.reset(env.privileged_state(robot))
            if self.expert.phase == self.stuck_at:
                target, grip = robot.tcp_pose_base, 1.0
            else:
                target, grip = self.expert.act(env.privileged_state(robot))
        a = action_from_target(robot.tcp_pose_base, target, grip)
        return Candidates(np.tile(a, (k, 1, 1)), np.zeros((k, 1, self.latent_dim), np.float32),
                          {"prefix": 0.0, "denoise": 0.0, "total": 0.0})


def loop_config(**safety):
    cfg = load_config().replace("reliability", mode="default", k=1, smd_gate=False, cqr=None, smd=None)
    cfg = cfg.replace("loop", cameras=("wrist",))
    return cfg.replace("safety", **safety) if safety else cfg


def test_the_loop_ends_on_the_full_predicate_and_names_the_failed_rule(tmp_path):
    cfg = loop_config()
    task = T.load_task("red_container_near_blue_bin")
    env = TaskEnv(cfg)
    try:
        # The expert through the loop: success, not before the object is released and at rest.
        poses_ok = []

        def watch(rec):
            poses_ok.append(T.evaluate(task, env.initial_poses, env.object_poses()).success)

        ok = run_twin_episode(cfg, env, (ScriptedPolicy(env), None, None, None), task, "standard", 11,
                              tmp_path / "ok", observers=(watch,))
        assert ok.success and ok.end_reason == "success"
        assert env.last_outcome.success and env.last_outcome.metrics["moved_contact_force_n"] == 0.0
        first_pose_ok = poses_ok.index(True) + 1
        assert ok.steps >= first_pose_ok + 5, (ok.steps, first_pose_ok)   # the old predicate ended it held
        # Stuck holding the object at the goal: the predicate never holds.
        held = run_twin_episode(cfg, env, (ScriptedPolicy(env, stuck_at="release"), None, None, None), task,
                                "standard", 11, tmp_path / "held", max_steps=ok.steps + 5)
        assert held.success is False
        assert held.end_reason.startswith("max_steps (not released: the robot presses on red_container"), \
            held.end_reason
    finally:
        env.close()


def test_a_protective_stop_on_the_table_says_the_stop_and_the_collision(tmp_path):
    cfg = loop_config(mode="observe")
    task = T.load_task("yellow_box_between_cubes")
    env = TaskEnv(cfg)
    try:
        env.reset(task, "standard", 0, render=False)
        down = np.array(env.arm.read().tcp_pose_base, float)
        down[:3] = [0.35, 0.0, -0.02]          # 2 cm into the table top
        result = run_twin_episode(cfg, env, (ScriptedPolicy(env, target=down), None, None, None), task,
                                  "standard", 0, tmp_path / "stop", max_steps=60)
    finally:
        env.close()
    assert result.success is False and result.protective_stop
    # The stop ends the episode as the loop sees it (``protective_stop`` or, when it comes inside
    # a servoL, ``robot_fault: servoL() returned False ...``), then the twin's cause, then the rule.
    reason = result.end_reason
    assert reason.startswith(("protective_stop", "robot_fault")), reason
    assert "[twin: contact force" in reason and reason.endswith(")") and "(collision: gripper touched table with" in reason
