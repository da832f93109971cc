"""One task episode through the control loop: the engine that ``run``, ``campaign`` and
``evaluate-policy`` share.

:func:`run_episode` runs the loop on any arm and cameras and writes every step to ``folder``
(``steps.jsonl``, then ``episode.json``). :func:`run_twin_episode` is it on the twin: the
scene comes from ``(task, condition, seed)`` (``envs.task_env.TaskEnv``), the task's success
predicate ends the episode, and the task's verdict on the final poses is its ``success``.
:func:`run_episodes` runs several and keeps ``summary.json``; :class:`SignalStop` makes
SIGINT / SIGTERM end such a run cleanly.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Self

from reconvla_ur5.control.operator import (
    LoopStatus,
    OperatorChannel,
    SceneView,
    Trial,
    TrialPlace,
)
from reconvla_ur5.stop_signals import StopSignals


def run_episode(cfg, arm, cameras: dict, parts, task, condition: str, seed: int, folder: Path, *,
                max_steps: int | None = None, operator: OperatorChannel | None = None,
                trial: TrialPlace | None = None, observers: tuple = (), decision_observers: tuple = (),
                done: Callable[[], bool] | None = None, twin: SceneView | None = None,
                before_finish: Callable | None = None):
    """Run one episode of ``task`` on ``arm`` with ``cameras`` (stopped at the end) and return
    its ``EpisodeResult``.

    ``parts`` is ``(policy, cqr, smd, threshold)`` as ``control.build`` loads them;
    ``operator`` the channel a panel or the caller watches: the episode is announced on it as a
    ``Trial`` at ``trial``'s place in the run (first of one, named after ``folder``, when not
    given), with ``arm`` and the ``twin``'s scene (``None`` on a real cell);
    ``observers`` subscribe to the steps and ``decision_observers`` to the decisions, for this
    episode only; ``done`` ends it early;
    ``before_finish(result)`` runs before ``episode.json`` is written (a verdict, a label).
    """
    from reconvla_ur5.control.build import make_loop
    from reconvla_ur5.control.records import EpisodeWriter

    operator = operator if operator is not None else OperatorChannel()
    loop = make_loop(cfg, arm, cameras, *parts, operator)
    place = trial or TrialPlace(index=0, total=1, name=folder.name)
    operator.begin_trial(Trial(name=place.name, index=place.index, total=place.total, task=task.name,
                               condition=condition, mode=cfg.reliability.mode, k=cfg.reliability.k, seed=seed,
                               folder=folder), arm=arm, scene=twin)
    for obs in observers:
        operator.subscribe(obs)
    for obs in decision_observers:
        operator.subscribe_decisions(obs)
    writer = EpisodeWriter(folder)
    try:
        result = loop.run_episode(task.instruction, seed=seed, max_steps=max_steps or task.max_steps,
                                  writer=writer, done=done, meta={"task": task.name, "condition": condition})
    finally:
        for obs in observers:
            operator.unsubscribe(obs)
        for obs in decision_observers:
            operator.unsubscribe_decisions(obs)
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
    by the task's predicate over the whole trial (``tasks.evaluate``: contacts since the start,
    the protective stop, released, at rest, the relation); the full predicate is also the
    loop's ``done``, so an episode does not end while the object is held. A protective stop's
    cause, which RTDE does not report, is taken from the twin into ``end_reason``; a failed
    verdict appends the first rule that failed, e.g. ``max_steps (not released: ...)`` or
    ``protective_stop [twin: ...] (collision: ...)``. ``env.last_outcome`` keeps the verdict
    (``tasks.Outcome``, with its figures) for the caller."""
    from reconvla_ur5.camera.twin import twin_cameras

    env.reset(task, condition, seed, render=False)

    def verdict(result) -> None:
        cause = env.twin.controller.protective_stop_reason
        if result.protective_stop and cause:
            result.end_reason += f" [twin: {cause}]"
        stop = cause or ("reported by the controller" if result.protective_stop else "")
        outcome = env.outcome(protective_stop=stop)
        result.success = bool(outcome.success)
        if not outcome.success:
            if result.end_reason == "max_steps":
                result.end_reason += f" ({outcome.reason})"
            elif result.protective_stop:  # the stop is said already ("protective_stop", "robot_fault: ...")
                rest = [f for f in outcome.failures if not f.startswith("protective stop")]
                result.end_reason += f" ({rest[0]})" if rest else ""
            elif result.end_reason == "success":  # the predicate held at the last step, not at the end
                result.end_reason = f"success_lost ({outcome.reason})"
        if before_finish is not None:
            before_finish(result)

    return run_episode(cfg, env.arm, twin_cameras(env.twin, cfg.loop.cameras), parts, task, condition, seed,
                       folder, done=env.success, twin=env.twin, before_finish=verdict, **kwargs)


SUMMARY_FIELDS = ("task, condition, mode, seed, success, halted_by_smd, protective_stop, steps, end_reason, "
                  "halts, holds, smd_gate, safety_mode, scores.{cqr_chosen,cqr_min,smd}.{max,mean,final}, "
                  "operator_label.{success,note,labelled_at} (panel)")
# The rules, leading ``end_reason`` as control.loop writes it, that end an episode in a fault of
# the robot (the lost controller is a robot_fault). Every other end is an outcome of the
# episode: success, max_steps, a halt, a lost policy server, the watchdog.
ROBOT_FAULT_RULES = ("protective_stop", "emergency_stop", "robot_fault")
# The loop could not act (the policy failed or went silent, a camera's frames went stale, no
# candidate was valid, a command failed its last check): the arm held and was stopped.
LOOP_FAULT_RULES = ("policy_error", "watchdog", "unsafe_command", "held ")


def ended_in_robot_fault(episode: dict) -> bool:
    """Whether a ``summary.json`` episode ended in a robot fault (or saw a protective stop)."""
    return bool(episode["protective_stop"]) or episode["end_reason"].startswith(ROBOT_FAULT_RULES)


def ended_in_loop_fault(episode: dict) -> bool:
    """Whether a ``summary.json`` episode ended because the loop could not act (``LOOP_FAULT_RULES``)."""
    return episode["end_reason"].startswith(LOOP_FAULT_RULES)


class TwinCell:
    """Episodes on the twin: a fresh seeded scene each (``TaskEnv``), judged by the task."""

    def __init__(self, cfg):
        from reconvla_ur5.envs.task_env import TaskEnv

        self.cfg, self.env = cfg, TaskEnv(cfg)

    def run(self, parts, task, condition: str, seed: int, folder: Path, **kwargs):
        return run_twin_episode(self.cfg, self.env, parts, task, condition, seed, folder, **kwargs)

    def close(self) -> None:
        self.env.close()


class UR5Cell:
    """Episodes on a real arm: the scene is the real one, ``success`` stays for the operator.
    The controller and cameras are opened per episode and released before the operator
    labels it (that may take a while)."""

    def __init__(self, cfg):
        self.cfg = cfg

    def run(self, parts, task, condition: str, seed: int, folder: Path, *, before_finish=None, **kwargs):
        from reconvla_ur5.control.build import open_ur5
        from reconvla_ur5.robot.arm import make_arm

        backend, cameras = open_ur5(self.cfg)
        connected = [True]

        def disconnect_then_finish(result) -> None:
            backend.disconnect()
            connected[0] = False
            if before_finish is not None:
                before_finish(result)

        try:
            return run_episode(self.cfg, make_arm(self.cfg, backend), cameras, parts, task, condition, seed, folder,
                               before_finish=disconnect_then_finish, **kwargs)
        finally:
            if connected[0]:
                backend.disconnect()

    def close(self) -> None:
        pass


def run_episodes(cfg, *, task_name: str, condition: str, episodes: int, seed: int, out: Path,
                 max_steps: int | None = None, command: str = "run", operator: OperatorChannel | None = None,
                 progress: Callable | None = None) -> dict:
    """Run the episodes and write ``summary.json`` (atomically, after every episode); returns
    the summary.

    ``operator`` (an ``OperatorChannel``) lets a panel or the command line watch the steps and
    answer SMD halts; ``progress(name, steps)``, when given, makes a step observer for each
    episode (with a ``close()``)."""
    from reconvla_ur5.control.build import (
        check_parts,
        load_policy,
        load_reliability,
        open_cell,
    )
    from reconvla_ur5.envs.tasks import load_task
    from reconvla_ur5.files import write_json_atomic

    task = load_task(task_name)
    steps_limit = max_steps or task.max_steps
    # Load everything that can be missing before touching the robot.
    cqr, smd, threshold = load_reliability(cfg)
    policy = load_policy(cfg)
    try:
        check_parts(cfg, policy, cqr, smd)
    except ValueError:
        _close(policy)
        raise
    operator = operator if operator is not None else OperatorChannel()
    summary = {"command": command, "config": cfg.source, "robot": cfg.robot.kind, "safety_mode": cfg.safety.mode,
               "smd_gate": cfg.reliability.smd_gate, "smd_threshold": threshold, "k": cfg.reliability.k,
               "fields": SUMMARY_FIELDS, "episodes": []}
    out.mkdir(parents=True, exist_ok=True)
    cell = open_cell(cfg)
    try:
        for i in range(episodes):
            # Idle between episodes: the one before is recorded, so a signal may stop the run at once.
            operator.set_status(LoopStatus.IDLE)
            if operator.run_aborted:  # a panel's abort or a signal ends the run, not just the episode
                break
            ep_seed = seed + i
            name = f"{task.name}-{condition}-{cfg.reliability.mode}-s{ep_seed}"
            bar = progress(name, steps_limit) if progress is not None else None

            def label(result, name=name):
                if operator.label_trials:  # the operator judges the trial on the panel before the next one
                    result.operator_label = operator.wait_for_label(name)
                    if result.success is None and result.operator_label is not None:
                        result.success = result.operator_label["success"]

            try:
                result = cell.run((policy, cqr, smd, threshold), task, condition, ep_seed, out / "episodes" / name,
                                  max_steps=steps_limit, operator=operator, observers=(bar,) if bar else (),
                                  trial=TrialPlace(index=i, total=episodes, name=name), before_finish=label)
            finally:
                if bar is not None:
                    bar.close()
            summary["episodes"].append(result.to_json())
            write_json_atomic(out / "summary.json", summary)
    finally:
        cell.close()
        _close(policy)
    return summary


class SignalStop(StopSignals):
    """SIGINT and SIGTERM end a run of :func:`run_episodes` cleanly, in the main thread (the
    only one that may set handlers): while ``with SignalStop(operator) as stop:`` is open the
    first such signal aborts the run (no further episode) and raises
    :class:`~reconvla_ur5.control.loop.Interrupted`, which the loop ends the running episode on
    — through ``arm.close()``, its record written, ``end_reason`` "interrupted by signal ...".
    While a finished episode is being recorded (the loop's status ``done``) nothing is raised:
    the run stops once the record and the summary are written. Raised outside an episode
    (loading, connecting), it ends the ``with`` block there. :attr:`signum` is the signal that
    came; later ones are ignored (``StopSignals``)."""

    def __init__(self, operator: OperatorChannel):
        super().__init__(self._stop)
        self.operator = operator

    def __enter__(self) -> Self:
        # Imported here: the loop brings the reliability layer, which `--help` does without.
        from reconvla_ur5.control.loop import Interrupted

        self._interrupted = Interrupted
        return super().__enter__()

    def __exit__(self, exc_type, exc, tb) -> bool:
        super().__exit__(exc_type, exc, tb)
        return isinstance(exc, self._interrupted)

    def _stop(self, signum: int) -> None:
        self.operator.abort_run()  # no further episode, and a halted loop stops waiting
        if self.operator.status != LoopStatus.DONE:
            raise self._interrupted(signum)


def _close(policy) -> None:
    """Release what a policy holds beyond memory (a remote policy's connection)."""
    close = getattr(policy, "close", None)
    if close is not None:
        close()


def describe(summary: dict) -> str:
    """A short human summary of the episodes."""
    lines = []
    for ep in summary["episodes"]:
        ok = {True: "success", False: "failure", None: "not judged"}[ep["success"]]
        lines.append(f"{ep['task']} [{ep['condition']}, {ep['mode']}, seed {ep['seed']}]: {ok} after "
                     f"{ep['steps']} steps — {ep['end_reason']}")
        lines.append(f"  SMD halts: {ep['halts']}, holds: {ep['holds']}, protective stop: "
                     f"{'yes' if ep['protective_stop'] else 'no'}")
        c, s = ep["ranges"]["cqr_chosen"], ep["ranges"]["smd"]
        if c[0] is not None:
            lines.append(f"  CQR bound of the executed candidate: {c[0]:.4f} .. {c[1]:.4f}")
        if s[0] is not None:
            thr = summary.get("smd_threshold")
            lines.append(f"  SMD: {s[0]:.2f} .. {s[1]:.2f}" + (f" (threshold {thr:.2f})" if thr else ""))
        d = ep["decision_ms"]
        if d["mean"] is not None:
            lines.append(f"  per step (decision + servo): mean {d['mean']:.0f} ms, p50 {d['p50']:.0f} ms, "
                         f"p99 {d['p99']:.0f} ms")
    return "\n".join(lines)
