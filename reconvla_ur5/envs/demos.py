"""Scripted-expert demonstrations on the twin as a LeRobotDataset v3 (``reconvla-ur5 record-demos``).

::

    reconvla-ur5 record-demos --task all --condition standard --episodes 50 --seed 0 --out DIR

Episode ``i`` of every task runs with seed ``S + i`` (the task's layout and the condition's
draw come from that seed, ``tasks.sample_layout`` / ``conditions.draw_condition``), so a set
is reproducible from its command line. Each decision records both camera frames, the 8-D
state and the 7-D action the expert sent (``task_env.TaskEnv``: the control loop's path);
frames are 128x128 RGB at fps = 10.

Noise injection (DART, Laskey et al. 2017), off unless asked for: with ``--noise-pos-m`` /
``--noise-yaw-rad`` the *executed* action is the expert's plus a seeded, bounded,
temporally correlated offset of the target (position and yaw; the grip command untouched),
while the *recorded* action stays the expert's own — computed from the state actually
reached, so it is the correction back to the expert's path. Each episode draws its noise
level uniformly between 0 and the given standard deviations, so a set spans clean to noisy
executions; ``--start-jitter-rad`` starts each episode from a perturbed arm pose. The
episode's seed, level and start pose are in ``summary.json``.

Failures are **not** written to the dataset: an episode enters it only when the expert
finished and the task's success predicate holds, so the training set holds successes only.
Every episode, recorded or not, is listed in ``summary.json`` with its verdict and reason
(``recorded`` says which; ``dataset_episode_index`` links a recorded one to the dataset).

Output: ``DIR`` is the dataset root (``meta/``, ``data/``, ``videos/``; load it with
``LeRobotDataset("local/<DIR name>", root=DIR, video_backend="pyav")``) plus
``DIR/summary.json``. Everything is written under ``DIR.partial`` and renamed to ``DIR`` at
the end, so ``DIR`` is never half-written; ``summary.json`` there is rewritten atomically
after every episode to show progress.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from reconvla_ur5.conventions import CAMERAS, action_from_target
from reconvla_ur5.envs.expert import ScriptedExpert
from reconvla_ur5.envs.task_env import TaskEnv
from reconvla_ur5.envs.tasks import Task, rng_for
from reconvla_ur5.files import write_json_atomic
from reconvla_ur5.policy.dataset import FPS, ROBOT_TYPE, demo_features, scheduling_kept
from reconvla_ur5.robot.arm import RobotFault
from reconvla_ur5.rotations import compose_rotvec
from reconvla_ur5.twin.constants import HOME_Q_RAD


@dataclass(frozen=True)
class ExecutionNoise:
    """DART-style noise on what the expert's episode executes (SI units).

    The offset of the executed target follows an AR(1) process with coefficient
    ``correlation`` and stationary standard deviation ``level · pos_std_m`` (x, y;
    ``z_fraction`` of it along z, where the table and the object tops are close) and
    ``level · yaw_std_rad`` about the vertical, clipped to ``pos_max_m`` (norm) and
    ``yaw_max_rad``; ``level`` is drawn per episode from U[0, 1]. ``start_jitter_rad``
    perturbs the start pose: base, shoulder, elbow and wrist 3 by up to that much each,
    wrist 1 by minus the shoulder's and elbow's sum, so the tool still points down.
    ``slip_fraction`` of the episodes get a slipped grasp: from ``slip_after_steps``
    decisions into the first lift to its end the executed grip is forced open (the label
    stays the expert's), the object falls back, and the expert's re-grasp is recorded.
    """

    pos_std_m: float = 0.0
    yaw_std_rad: float = 0.0
    correlation: float = 0.7
    z_fraction: float = 0.5
    pos_max_m: float = 0.015
    yaw_max_rad: float = 0.25
    start_jitter_rad: float = 0.0
    slip_fraction: float = 0.0
    slip_after_steps: int = 1      # decisions into the lift before the fingers open

    def __post_init__(self):
        if not 0.0 <= self.slip_fraction <= 1.0:
            raise ValueError(f"noise slip_fraction: expected a number in [0, 1], got {self.slip_fraction!r}")
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"noise {name}: expected a finite number >= 0, got {value!r}")
        if self.correlation >= 1:
            raise ValueError(f"noise correlation: expected a number in [0, 1), got {self.correlation!r}")
        if self.pos_std_m > 0.02 or self.yaw_std_rad > 0.3 or self.start_jitter_rad > 0.3:
            raise ValueError("noise: at most 0.02 m, 0.3 rad and a 0.3 rad start jitter "
                             f"(beyond that the executions leave the tasks), got {self}")

    @property
    def active(self) -> bool:
        return self.pos_std_m > 0 or self.yaw_std_rad > 0


class NoiseProcess:
    """One episode's offsets; :meth:`perturb` turns the expert's action into the executed one."""

    def __init__(self, noise: ExecutionNoise, rng: np.random.Generator):
        self.noise, self.rng = noise, rng
        self.level = float(rng.uniform(0.0, 1.0)) if noise.active else 0.0
        self.offset = np.zeros(4)   # dx, dy, dz, dyaw of the executed target

    def perturb(self, action: np.ndarray) -> np.ndarray:
        n, rho = self.noise, self.noise.correlation
        if self.level == 0.0:
            return action
        std = self.level * np.array([n.pos_std_m, n.pos_std_m, n.z_fraction * n.pos_std_m, n.yaw_std_rad])
        self.offset = rho * self.offset + math.sqrt(1 - rho * rho) * std * self.rng.standard_normal(4)
        norm = float(np.linalg.norm(self.offset[:3]))
        if norm > n.pos_max_m:
            self.offset[:3] *= n.pos_max_m / norm
        self.offset[3] = float(np.clip(self.offset[3], -n.yaw_max_rad, n.yaw_max_rad))
        executed = np.array(action, dtype=np.float32)
        executed[:3] += self.offset[:3]
        # The target's rotation turned about the base's z: R' = Rz(δ) · R_target.
        executed[3:6] = compose_rotvec([0.0, 0.0, self.offset[3]], action[3:6])
        return executed


def start_pose(noise: ExecutionNoise, rng: np.random.Generator) -> np.ndarray:
    """The arm's joints at the start: home, or home perturbed (``ExecutionNoise.start_jitter_rad``)."""
    q = np.array(HOME_Q_RAD, dtype=float)
    if noise.start_jitter_rad > 0:
        d = rng.uniform(-noise.start_jitter_rad, noise.start_jitter_rad, 4)
        q[[0, 1, 2, 5]] += d
        q[3] -= d[1] + d[2]   # shoulder, elbow and wrist 1 axes are parallel: keep their sum
    return q


def run_expert_episode(env: TaskEnv, task: Task, condition: str, seed: int, render: bool = True,
                       noise: ExecutionNoise = ExecutionNoise()) -> dict:
    """One expert episode. Returns ``frames`` (list of dicts for ``add_frame``, without
    ``task``) and the verdict: ``success``, ``reason``, ``steps``, ``protective_stop``, ...;
    with ``noise``, the executed actions are perturbed (the recorded ones are the expert's)
    and ``noise`` in the result says how."""
    rng = rng_for(seed, "noise", task.name)
    q0 = start_pose(noise, rng)
    process = NoiseProcess(noise, rng)
    slip = noise.slip_fraction > 0 and bool(rng.uniform() < noise.slip_fraction)
    lift_steps = 0   # decisions of the first lift so far
    obs = env.reset(task, condition, seed, render=render, q0=q0)
    expert = ScriptedExpert(task)
    expert.reset(env.privileged_state(obs.robot))
    frames, fault, clamped = [], None, 0
    for _ in range(task.max_steps):
        target, grip = expert.act(env.privileged_state(obs.robot))
        action = action_from_target(obs.robot.tcp_pose_base, target, grip)
        frame = {"observation.state": obs.state, "action": action}
        frame.update({f"observation.images.{c}": img for c, img in obs.images.items()})
        frames.append(frame)
        executed = process.perturb(action)
        if slip and expert.regrasps == 0 and expert.phase == "lift":
            lift_steps += 1
            if lift_steps > noise.slip_after_steps:
                executed = np.array(executed, dtype=np.float32)
                executed[6] = 0.0
        try:
            obs = env.step(executed, obs.robot, render=render)
        except RobotFault as err:
            fault = err
            break
        clamped += bool(env.sent.verdict is not None and env.sent.verdict.clamped)
        if expert.done:
            break
    outcome = env.outcome()
    if fault is not None:
        reason = f"robot fault: {fault.reason}"
    elif not expert.done:
        reason = f"expert not done after {task.max_steps} steps (phase {expert.phase})"
    else:
        reason = outcome.reason
    success = fault is None and expert.done and outcome.success
    metrics = {k: round(float(v), 5) for k, v in outcome.metrics.items() if not k.startswith("tilt_deg.")}
    return {"frames": frames, "success": bool(success), "reason": "" if success else reason,
            "steps": len(frames), "protective_stop": bool(fault is not None and fault.protective_stop),
            "clamped_steps": clamped, "regrasps": expert.regrasps, "metrics": metrics,
            "noise": {**asdict(noise), "level": round(process.level, 6), "slip": slip,
                      "start_q_rad": [round(float(v), 6) for v in q0]}}


def record(config, tasks: list[Task], condition: str, episodes: int, seed: int, out: Path,
           command: str = "", log=print, noise: ExecutionNoise = ExecutionNoise()) -> dict:
    """Record ``episodes`` expert episodes per task into the dataset ``out`` on the twin of the
    loop configuration ``config``; returns the summary."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = out.resolve()
    # A fixed ``.partial`` name rather than files.atomic_folder: LeRobotDataset.create wants a
    # root that does not exist yet, and the progress summary is read there while recording.
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)   # a previous run of this command that did not finish
    env = TaskEnv(config)
    dataset = LeRobotDataset.create(repo_id=f"local/{out.name}", fps=FPS, root=partial, robot_type=ROBOT_TYPE,
                                    use_videos=True, video_backend="pyav",
                                    features=demo_features(CAMERAS, env.options.image_size))
    summary = {"command": command, "condition": condition, "first_seed": seed, "episodes_per_task": episodes,
               "fps": FPS, "noise": asdict(noise), "failure_policy": "failed episodes are not written to the dataset; "
                                             "they are listed here with recorded = false",
               "tasks": {}, "episodes": []}
    t_start = time.perf_counter()
    n_recorded = 0
    try:
        for task in tasks:
            t_task = time.perf_counter()
            for i in range(episodes):
                t_ep = time.perf_counter()
                ep = run_expert_episode(env, task, condition, seed + i, noise=noise)
                frames = ep.pop("frames")
                ep_index = None
                if ep["success"]:
                    for frame in frames:
                        dataset.add_frame({**frame, "task": task.instruction})
                    with scheduling_kept():
                        dataset.save_episode()
                    ep_index, n_recorded = n_recorded, n_recorded + 1
                record_ = {"task": task.name, "instruction": task.instruction, "condition": condition,
                           "mode": "expert", "seed": seed + i, "success": ep["success"], "halted_by_smd": False,
                           "recorded": ep_index is not None, "dataset_episode_index": ep_index,
                           "wall_s": round(time.perf_counter() - t_ep, 3), **ep, "scores": {}}
                summary["episodes"].append(record_)
                log(f"record-demos: {task.name} seed {seed + i}: "
                    f"{'success' if ep['success'] else 'FAILED (' + ep['reason'] + ')'} in {ep['steps']} steps, "
                    f"{record_['wall_s']:.1f} s")
                done = [e for e in summary["episodes"] if e["task"] == task.name]
                wall = time.perf_counter() - t_task
                summary["tasks"][task.name] = {
                    "attempted": len(done), "succeeded": sum(e["success"] for e in done),
                    "success_rate": sum(e["success"] for e in done) / len(done), "wall_s": round(wall, 1)}
                summary["recorded_episodes"] = n_recorded
                summary["recorded_frames"] = sum(e["steps"] for e in summary["episodes"] if e["recorded"])
                summary["wall_s"] = round(time.perf_counter() - t_start, 1)
                summary["episodes_per_minute"] = round(len(summary["episodes"]) / summary["wall_s"] * 60, 2)
                write_json_atomic(partial / "summary.json", summary)
    finally:
        env.close()
        with scheduling_kept():
            dataset.finalize()
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return summary
