"""D_τ collected closed-loop on the twin: the policy acts, the scripted expert labels.

For each task and each of ``layouts`` seeded scenes, ``n_seeds`` rollouts run — rollout
``s`` draws all its noise from one generator seeded from ``(seed, group, s)``, the way the
control loop seeds an episode. At every decision the policy samples one chunk from the
current observation and its first action is executed (``TaskEnv.step``: the loop's servo
and safety path); the scripted expert, given the privileged state of that same moment,
says what it would have commanded, which is ``a_gt``. So D_τ covers the states the
policy itself visits, including the ones the demonstrations never show.

The split unit is the scene (task, layout): all rollouts of one scene go to one split,
since they start from the same state.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from reconvla_ur5.conventions import ACTION_DIM
from reconvla_ur5.policy.protocol import Observation, Policy

from .cqr import DTau, frame_generator

# Scene ids of tasks are spaced by this, so a group id names (task, layout) uniquely.
_GROUP_STRIDE = 100_000


def collect_closed_loop(policy: Policy, tasks: Sequence[str], condition: str, layouts: int,
                        n_seeds: int, *, layout_seed: int = 1000, seed: int = 0,
                        max_steps: int | None = None) -> tuple[DTau, list[dict]]:
    """Roll the policy out on the twin and label every visited state with the expert.

    ``layouts`` scenes per task use layout seeds ``layout_seed .. layout_seed + layouts − 1``
    (default 1000: away from ``record-demos``' seeds 0, 1, …, so the scenes are not the
    demonstrations'). ``max_steps`` caps a rollout (default: the task's own). Returns D_τ and
    one summary per rollout (task, layout seed, noise seed, steps, success, end).
    """
    from reconvla_ur5.robot.arm import RobotFault
    from reconvla_ur5.conventions import action_from_target
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.envs.task_env import TaskEnv
    from reconvla_ur5.envs.expert import ScriptedExpert
    from reconvla_ur5.envs.tasks import load_task

    if min(int(layouts), int(n_seeds)) < 1:
        raise ValueError(f"--episodes and --seeds must be positive; got {layouts}, {n_seeds}")
    env = TaskEnv(load_config())
    lat, act, gt, ep, fr, sd = [], [], [], [], [], []
    rollouts: list[dict] = []
    try:
        for ti, name in enumerate(tasks):
            task = load_task(name)
            steps_cap = task.max_steps if max_steps is None else min(int(max_steps), task.max_steps)
            for li in range(int(layouts)):
                group = ti * _GROUP_STRIDE + li
                for s in range(int(n_seeds)):
                    obs = env.reset(task, condition, layout_seed + li)
                    expert = ScriptedExpert(task)
                    expert.reset(env.privileged_state(obs.robot))
                    policy.reset()
                    gen = frame_generator(seed, group, s)
                    end, success, t = "max_steps", False, 0
                    for t in range(steps_cap):
                        target, grip = expert.act(env.privileged_state(obs.robot))
                        a_gt = action_from_target(obs.robot.tcp_pose_base, target, grip)
                        c = policy.sample(Observation(obs.images, obs.state, env.instruction,
                                                      obs.sim_time_s), 1, gen)
                        z, a = np.asarray(c.latents)[0, 0], np.asarray(c.actions)[0, 0]
                        if z.shape != (policy.latent_dim,) or a.shape != (ACTION_DIM,):
                            raise ValueError(f"policy returned latents {np.shape(c.latents)} / "
                                             f"actions {np.shape(c.actions)}; expected "
                                             f"(1, H, {policy.latent_dim}) / (1, H, 7)")
                        if not (np.isfinite(z).all() and np.isfinite(a).all()):
                            raise ValueError(f"policy returned NaN/inf in {name} layout "
                                             f"{layout_seed + li} seed {s} step {t}")
                        lat.append(z)
                        act.append(a)
                        gt.append(np.asarray(a_gt, dtype=np.float32))
                        ep.append(group)
                        fr.append(t)
                        sd.append(s)
                        try:
                            obs = env.step(a, obs.robot)
                        except RobotFault as fault:
                            end = f"robot fault: {fault.reason}"
                            break
                        if env.success():
                            end, success = "success", True
                            break
                    rollouts.append({"task": name, "condition": condition,
                                     "layout_seed": layout_seed + li, "noise_seed": s,
                                     "group": group, "steps": t + 1, "success": success,
                                     "end": end})
    finally:
        env.close()
    n = len(lat)
    if n == 0:
        raise ValueError("closed-loop collection produced no rows")
    d = DTau(latents=np.asarray(lat, np.float32), actions=np.asarray(act, np.float32),
             actions_gt=np.asarray(gt, np.float32), episodes=np.asarray(ep, np.int64),
             frames=np.asarray(fr, np.int64), seeds=np.asarray(sd, np.int64),
             observations=np.arange(n, dtype=np.int64))
    return d, rollouts
