"""One task episode on the twin through the control loop: the engine that ``run``, ``campaign``
and ``evaluate-policy`` share.

The episode's scene comes from ``(task, condition, seed)`` (``sim.episode.TaskEnv``), the
loop runs until the task's success predicate holds or it ends otherwise, and the task's
verdict on the final poses is the episode's ``success``. Every step is written to
``folder`` (``steps.jsonl``, then ``episode.json``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable


def run_twin_episode(cfg, env, parts, task, condition: str, seed: int, folder: Path, *,
                     max_steps: int | None = None, operator=None, trial: dict | None = None,
                     observers: tuple = (), before_finish: Callable | None = None):
    """Run one episode of ``task`` on ``env`` (a ``TaskEnv``, reset here) and return its
    ``EpisodeResult``.

    ``parts`` is ``(policy, cqr, smd, threshold)`` as ``control.build`` loads them;
    ``operator`` the channel a panel or the caller watches (``trial`` is announced on it);
    ``observers`` subscribe to the steps for this episode only; ``before_finish(result)``
    runs after the verdict and before ``episode.json`` is written (an operator's label).
    """
    from reconvla_ur5.camera.twin import twin_cameras
    from reconvla_ur5.control.build import make_loop
    from reconvla_ur5.control.operator import OperatorChannel
    from reconvla_ur5.control.records import EpisodeWriter

    operator = operator if operator is not None else OperatorChannel()
    env.reset(task, condition, seed, render=False)
    cameras = twin_cameras(env.twin, cfg.loop.cameras)
    loop = make_loop(cfg, env.arm, cameras, *parts, operator)
    operator.begin_trial(**{**(trial or {}), "task": task.name, "condition": condition,
                            "mode": cfg.reliability.mode, "k": cfg.reliability.k, "seed": seed,
                            "folder": folder, "arm": env.arm, "twin": env.twin})
    for obs in observers:
        operator.subscribe(obs)
    writer = EpisodeWriter(folder)
    try:
        result = loop.run_episode(task.instruction, seed=seed, max_steps=max_steps or task.max_steps,
                                  writer=writer, done=env.success,
                                  meta={"task": task.name, "condition": condition})
    finally:
        for obs in observers:
            operator.unsubscribe(obs)
        writer.close()
        for cam in cameras.values():
            cam.stop()
    cause = env.twin.controller.protective_stop_reason
    if result.protective_stop and cause:
        result.end_reason += f" [twin: {cause}]"  # the cause, which RTDE does not report
    outcome = env.outcome()
    result.success = bool(outcome.success)
    result.end_reason += f" ({outcome.reason})" if result.end_reason == "max_steps" else ""
    if before_finish is not None:
        before_finish(result)
    writer.finish(result)
    return result
