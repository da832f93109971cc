"""``reconvla-ur5 run``: episodes of a task on the twin or a UR5, through the control loop.

::

    reconvla-ur5 run --task wipes_near_red_cup --condition standard --mode cqr --k 10 \\
        --episodes 5 --seed 0 --robot twin --safety enforce --out out/run
    reconvla-ur5 run --robot ur5 --host 192.168.1.10 --config configs/ur5.toml --task ...

Everything not given on the command line comes from ``--config`` (default
``configs/sim.toml``). Writes ``OUT/summary.json`` (atomically, after every episode) and
``OUT/episodes/<task>-<condition>-<mode>-s<seed>/{steps.jsonl, episode.json}``.

On the twin each episode gets a fresh scene (task layout and condition drawn from the seed)
and the task's success predicate ends it early; on a UR5 the scene is the real one and
``success`` is left ``null`` (to be judged by the operator).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

SUMMARY_FIELDS = ("task, condition, mode, seed, success, halted_by_smd, protective_stop, steps, end_reason, "
                  "halts, holds, smd_gate, safety_mode, scores.{cqr_chosen,cqr_min,smd}.{max,mean,final}, "
                  "operator_label.{success,note,labelled_at} (panel)")


def add_arguments(parser: argparse.ArgumentParser, *, defaults_out: str) -> None:
    from reconvla_ur5.control.config import DEFAULT_CONFIG

    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="loop configuration (TOML)")
    parser.add_argument("--task", default="wipes_near_red_cup", help="task name (tasks/*.toml)")
    parser.add_argument("--condition", default="standard", help="shift condition (tasks/conditions.toml)")
    parser.add_argument("--mode", choices=("default", "random", "mean", "cqr"), help="selection mode")
    parser.add_argument("--k", type=int, help="candidates per decision")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 per episode)")
    parser.add_argument("--robot", choices=("twin", "ur5"), help="backend")
    parser.add_argument("--host", help="UR controller address (--robot ur5)")
    parser.add_argument("--safety", choices=("enforce", "observe"), help="safety layer mode")
    parser.add_argument("--no-smd-gate", action="store_true", help="record SMD but never halt on it")
    parser.add_argument("--on-halt", choices=("abort", "wait"),
                        help="after an SMD halt: end the episode, or wait for the operator (type r / a + Enter)")
    parser.add_argument("--max-steps", type=int, help="actions per episode (default: the task's max_steps)")
    parser.add_argument("--out", type=Path, default=Path(defaults_out), help="output folder")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def config_from_args(args):
    """The configuration file with the command line's overrides applied."""
    from reconvla_ur5.control.config import load_config

    cfg = load_config(args.config)
    if args.robot or args.host:
        cfg = cfg.replace("robot", **{k: v for k, v in (("kind", args.robot), ("host", args.host)) if v})
    rel = {k: v for k, v in (("mode", args.mode), ("k", args.k)) if v is not None}
    if args.no_smd_gate:
        rel["smd_gate"] = False
    if rel:
        cfg = cfg.replace("reliability", **rel)
    if args.safety:
        cfg = cfg.replace("safety", mode=args.safety)
    if args.on_halt:
        cfg = cfg.replace("loop", on_halt=args.on_halt)
    return cfg


class Progress:
    """A one-line live display of the running episode (tqdm), fed by the operator channel."""

    def __init__(self, total: int, label: str, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=label, unit="step", leave=True, file=sys.stderr)

    def __call__(self, record) -> None:
        if self.bar is None:
            return
        bounds = [b for b in (record.cqr_bounds or []) if b is not None]
        smd = record.smd if record.smd is not None and record.smd == record.smd else None  # NaN: no SMD
        post = {"smd": f"{smd:.2f}" if smd is not None else "-", "zone": record.zone or "-"}
        if bounds and record.chosen_index is not None:
            post["cqr"] = f"{record.cqr_bounds[record.chosen_index]:.3f}"
        if record.event:
            post["event"] = record.event
        self.bar.set_postfix(post, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _prompt_on_halt(record) -> None:
    from reconvla_ur5.control.records import EVENT_SMD_HALT

    if record.event == EVENT_SMD_HALT:
        print(f"\nSMD halt at step {record.step}: {record.detail}. The arm is stopped; type r + Enter to "
              f"resume, a + Enter to abort.", file=sys.stderr)


def run_episodes(cfg, *, task_name: str, condition: str, episodes: int, seed: int, out: Path,
                 max_steps: int | None = None, progress: bool = True, command: str = "run",
                 operator=None) -> dict:
    """Run the episodes and write ``summary.json``; returns the summary.

    ``operator`` (an ``OperatorChannel``) lets a panel watch the steps and answer SMD halts;
    without one, halts are answered on stdin when ``[loop] on_halt = "wait"``."""
    import torch

    from reconvla_ur5.control.build import load_policy, load_reliability
    from reconvla_ur5.control.episode import run_twin_episode
    from reconvla_ur5.control.operator import OperatorChannel, read_stdin_commands
    from reconvla_ur5.files import write_json_atomic
    from reconvla_ur5.sim.tasks import load_task

    torch.set_num_threads(1)  # tiny models on shared CPUs: threads contend (DESIGN.md)
    task = load_task(task_name)
    steps_limit = max_steps or task.max_steps
    # Load everything that can be missing before touching the robot.
    cqr, smd, threshold = load_reliability(cfg)
    policy = load_policy(cfg)
    if operator is None:
        operator = OperatorChannel()
        if cfg.loop.on_halt == "wait":
            read_stdin_commands(operator, sys.stdin)
            operator.subscribe(_prompt_on_halt)
    summary = {"command": command, "config": cfg.source, "robot": cfg.robot.kind, "safety_mode": cfg.safety.mode,
               "smd_gate": cfg.reliability.smd_gate, "smd_threshold": threshold, "k": cfg.reliability.k,
               "fields": SUMMARY_FIELDS, "episodes": []}
    out.mkdir(parents=True, exist_ok=True)
    env = None
    for i in range(episodes):
        if operator.run_aborted:  # a panel's abort ends the run, not just the episode
            break
        ep_seed = seed + i
        name = f"{task.name}-{condition}-{cfg.reliability.mode}-s{ep_seed}"
        folder = out / "episodes" / name
        bar = Progress(steps_limit, f"{name}", progress)

        def label(result, name=name):
            if operator.label_trials:  # the operator judges the trial on the panel before the next one
                result.operator_label = operator.wait_for_label(name)
                if result.success is None and result.operator_label is not None:
                    result.success = result.operator_label["success"]

        try:
            if cfg.robot.kind == "twin":
                from reconvla_ur5.sim.episode import TaskEnv

                env = env or TaskEnv(cfg)
                result = run_twin_episode(cfg, env, (policy, cqr, smd, threshold), task, condition, ep_seed,
                                          folder, max_steps=steps_limit, operator=operator, observers=(bar,),
                                          trial={"index": i, "total": episodes, "name": name},
                                          before_finish=label)
            else:
                result = _ur5_episode(cfg, (policy, cqr, smd, threshold), task, condition, ep_seed, folder,
                                      steps_limit, operator, {"index": i, "total": episodes, "name": name},
                                      bar, label)
        finally:
            bar.close()
        summary["episodes"].append(result.to_json())
        write_json_atomic(out / "summary.json", summary)
    if env is not None:
        env.close()
    return summary


def _ur5_episode(cfg, parts, task, condition, seed, folder, max_steps, operator, trial, bar, label):
    """One episode on a real arm: the scene is the real one, ``success`` stays for the operator."""
    from reconvla_ur5.control.build import make_arm, open_ur5
    from reconvla_ur5.control.episode import run_episode

    backend, cameras = open_ur5(cfg)
    connected = [True]

    def disconnect_then_label(result) -> None:  # the operator may take a while to judge
        backend.disconnect()
        connected[0] = False
        label(result)

    try:
        return run_episode(cfg, make_arm(cfg, backend), cameras, parts, task, condition, seed, folder,
                           max_steps=max_steps, operator=operator, trial=trial, observers=(bar,),
                           before_finish=disconnect_then_label)
    finally:
        if connected[0]:
            backend.disconnect()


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


def main(argv: list[str]) -> int:
    from reconvla_ur5.panel.cli import add_panel_arguments, check_panel_arguments, serve_run

    parser = argparse.ArgumentParser(prog="reconvla-ur5 run", description=__doc__.split("\n\n")[0])
    add_arguments(parser, defaults_out="out/run")
    add_panel_arguments(parser)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    try:
        if args.panel:
            check_panel_arguments(args)  # a bad bind is refused before anything loads or binds
            return serve_run(args, config_from_args(args))
        cfg = config_from_args(args)
        summary = run_episodes(cfg, task_name=args.task, condition=args.condition, episodes=args.episodes,
                               seed=args.seed, out=args.out, max_steps=args.max_steps, progress=not args.quiet)
    except (ValueError, FileNotFoundError, ConnectionError) as err:
        print(f"reconvla-ur5 run: {err}", file=sys.stderr)
        return 2
    print(describe(summary))
    print(f"summary: {args.out / 'summary.json'}")
    return 0
