"""One task episode through the control loop: the engine that ``run``, ``campaign`` and
``evaluate-policy`` share.

:func:`run_episode` runs the loop on any arm and cameras and writes every step to ``folder``
(``steps.jsonl``, then ``episode.json``). :func:`run_twin_episode` is it on the twin: the
scene comes from ``(task, condition, seed)`` (``sim.episode.TaskEnv``), the task's success
predicate ends the episode, and the task's verdict on the final poses is its ``success``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable


def run_episode(cfg, arm, cameras: dict, parts, task, condition: str, seed: int, folder: Path, *,
                max_steps: int | None = None, operator=None, trial: dict | None = None, observers: tuple = (),
                done: Callable[[], bool] | None = None, twin=None, before_finish: Callable | None = None):
    """Run one episode of ``task`` on ``arm`` with ``cameras`` (stopped at the end) and return
    its ``EpisodeResult``.

    ``parts`` is ``(policy, cqr, smd, threshold)`` as ``control.build`` loads them;
    ``operator`` the channel a panel or the caller watches (``trial`` is announced on it);
    ``observers`` subscribe to the steps for this episode only; ``done`` ends it early;
    ``before_finish(result)`` runs before ``episode.json`` is written (a verdict, a label).
    """
    from reconvla_ur5.control.build import make_loop
    from reconvla_ur5.control.operator import OperatorChannel
    from reconvla_ur5.control.records import EpisodeWriter

    operator = operator if operator is not None else OperatorChannel()
    loop = make_loop(cfg, arm, cameras, *parts, operator)
    operator.begin_trial(**{**(trial or {}), "task": task.name, "condition": condition,
                            "mode": cfg.reliability.mode, "k": cfg.reliability.k, "seed": seed,
                            "folder": folder, "arm": arm, "twin": twin})
    for obs in observers:
        operator.subscribe(obs)
    writer = EpisodeWriter(folder)
    try:
        result = loop.run_episode(task.instruction, seed=seed, max_steps=max_steps or task.max_steps,
                                  writer=writer, done=done, meta={"task": task.name, "condition": condition})
    finally:
        for obs in observers:
            operator.unsubscribe(obs)
        writer.close()
        for cam in cameras.values():
            cam.stop()
    if before_finish is not None:
        before_finish(result)
    writer.finish(result)
    return result


def run_twin_episode(cfg, env, parts, task, condition: str, seed: int, folder: Path, *,
                     before_finish: Callable | None = None, **kwargs):
    """:func:`run_episode` on ``env`` (a ``TaskEnv``, reset here to the seed's scene), judged
    by the task's predicate; a protective stop's cause, which RTDE does not report, is taken
    from the twin into ``end_reason``."""
    from reconvla_ur5.camera.twin import twin_cameras

    env.reset(task, condition, seed, render=False)

    def verdict(result) -> None:
        cause = env.twin.controller.protective_stop_reason
        if result.protective_stop and cause:
            result.end_reason += f" [twin: {cause}]"
        outcome = env.outcome()
        result.success = bool(outcome.success)
        result.end_reason += f" ({outcome.reason})" if result.end_reason == "max_steps" else ""
        if before_finish is not None:
            before_finish(result)

    return run_episode(cfg, env.arm, twin_cameras(env.twin, cfg.loop.cameras), parts, task, condition, seed,
                       folder, done=env.success, twin=env.twin, before_finish=verdict, **kwargs)
