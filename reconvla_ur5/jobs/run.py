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

SIGINT (Ctrl-C) and SIGTERM stop the arm through the loop's ending (``servoStop()``, then
``stopScript()``), record the episode as "interrupted by signal ...", write the summary and
start no further episode.

Exit codes:

* 0 — the episodes ran and each ended in success, max_steps, an SMD or an operator halt;
* 2 — bad input (command line, configuration, artifacts), or the UR controller, the cameras
  or the policy server cannot be reached at the start: one line on stderr;
* 3 — an episode ended in a robot fault: a protective or emergency stop, the lost
  controller, another command the robot refused (``control.episode.ROBOT_FAULT_RULES``);
* 4 — no robot fault, but an episode ended because the loop could not act: a policy error or
  a lost policy server, the decision watchdog, stale camera frames or no valid candidate for
  ``max_hold_steps`` in a row (``control.episode.LOOP_FAULT_RULES``); the arm held, then stopped;
* 128 + N — stopped by signal N: 130 for SIGINT, 143 for SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from reconvla_ur5.control.episode import (
    SignalStop,
    describe,
    ended_in_loop_fault,
    ended_in_robot_fault,
    run_episodes,
)

EXIT_BAD_INPUT, EXIT_ROBOT_FAULT, EXIT_LOOP_FAULT = 2, 3, 4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from reconvla_ur5.control.config import DEFAULT_CONFIG, ON_HALT, ROBOT_KINDS
    from reconvla_ur5.reliability.selection import MODES
    from reconvla_ur5.robot.safety import MODES as SAFETY_MODES

    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="loop configuration (TOML)")
    parser.add_argument("--task", default="wipes_near_red_cup", help="task name (tasks/*.toml)")
    parser.add_argument("--condition", default="standard", help="shift condition (tasks/conditions.toml)")
    parser.add_argument("--mode", choices=MODES, help="selection mode")
    parser.add_argument("--k", type=int, help="candidates per decision (1..control.config.MAX_K)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 per episode)")
    parser.add_argument("--robot", choices=ROBOT_KINDS, help="backend")
    parser.add_argument("--host", help="UR controller address (--robot ur5)")
    parser.add_argument("--safety", choices=SAFETY_MODES, help="safety layer mode")
    parser.add_argument("--no-smd-gate", action="store_true", help="record SMD but never halt on it")
    parser.add_argument("--on-halt", choices=ON_HALT,
                        help="after an SMD halt: end the episode, or wait for the operator (type r / a + Enter)")
    parser.add_argument("--max-steps", type=int, help="actions per episode (default: the task's max_steps)")
    parser.add_argument("--out", type=Path, default=Path("out/run"), help="output folder")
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
    """A one-line live display of the running episode (tqdm): a step observer, made per
    episode by ``run_episodes(progress=Progress)``."""

    def __init__(self, label: str, total: int):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=label, unit="step", leave=True, file=sys.stderr)

    def __call__(self, record) -> None:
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
        self.bar.close()


def _prompt_on_halt(record) -> None:
    from reconvla_ur5.control.records import EVENT_SMD_HALT

    if record.event == EVENT_SMD_HALT:
        print(f"\nSMD halt at step {record.step}: {record.detail}. The arm is stopped; type r + Enter to "
              f"resume, a + Enter to abort.", file=sys.stderr)


def operator_for(cfg):
    """The command line's operator channel: with ``[loop] on_halt = "wait"`` an SMD halt is
    answered on stdin."""
    from reconvla_ur5.control.operator import OperatorChannel, read_stdin_commands

    operator = OperatorChannel()
    if cfg.loop.on_halt == "wait":
        read_stdin_commands(operator, sys.stdin)
        operator.subscribe(_prompt_on_halt)
    return operator


def report(summary: dict, out: Path) -> None:
    print(describe(summary), flush=True)
    print(f"summary: {out / 'summary.json'}", flush=True)


def check_arguments(args) -> None:
    """Refuse numbers and an ``--out`` that argparse lets through (one-line ``ValueError``)."""
    from reconvla_ur5.control.config import MAX_K

    limits = (("--episodes", args.episodes, 1, None), ("--seed", args.seed, 0, None), ("--k", args.k, 1, MAX_K),
              ("--max-steps", args.max_steps, 1, None))
    for flag, value, low, high in limits:
        if value is None or (low <= value and (high is None or value <= high)):
            continue
        expected = f"an integer in {low}..{high}" if high else "a positive integer" if low else "a non-negative integer"
        raise ValueError(f"{flag}: expected {expected}, got {value}")
    existing = next(p for p in (args.out, *args.out.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"--out {args.out}: {existing} exists and is not a folder")


def main(argv: list[str]) -> int:
    from reconvla_ur5.jobs.with_panel import (
        add_panel_arguments,
        check_panel_arguments,
        serve_run,
    )

    parser = argparse.ArgumentParser(prog="reconvla-ur5 run", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    add_panel_arguments(parser)
    args = parser.parse_args(argv)
    try:
        check_arguments(args)
        if args.panel:
            check_panel_arguments(args)  # a bad bind is refused before anything loads or binds
            cfg = config_from_args(args)

            def start(run_cfg, settings, channel, out):
                report(run_episodes(run_cfg, task_name=settings.task, condition=settings.condition,
                                    episodes=settings.episodes, seed=settings.seed, out=out, max_steps=args.max_steps,
                                    operator=channel, progress=None if args.quiet else Progress), out)

            return serve_run(args, cfg, start)
        cfg = config_from_args(args)
        operator = operator_for(cfg)
        with SignalStop(operator) as stop:
            summary = run_episodes(cfg, task_name=args.task, condition=args.condition, episodes=args.episodes,
                                   seed=args.seed, out=args.out, max_steps=args.max_steps, operator=operator,
                                   progress=None if args.quiet else Progress)
    except (ValueError, OSError) as err:  # OSError: FileNotFoundError, ConnectionError, a name too long
        print(f"reconvla-ur5 run: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if stop.signum is not None:
        kept = f"summary: {args.out / 'summary.json'}" if (args.out / "summary.json").is_file() else "no episode ran"
        print(f"reconvla-ur5 run: interrupted by signal {signal.Signals(stop.signum).name}; the arm is stopped; "
              f"{kept}", file=sys.stderr)
        return 128 + stop.signum
    report(summary, args.out)
    for ended, what, code in ((ended_in_robot_fault, "a robot fault", EXIT_ROBOT_FAULT),
                              (ended_in_loop_fault, "a fault of the policy, a camera or the loop", EXIT_LOOP_FAULT)):
        faults = [ep for ep in summary["episodes"] if ended(ep)]
        if faults:
            print(f"reconvla-ur5 run: {len(faults)} of {len(summary['episodes'])} episode(s) ended in {what}: "
                  f"{faults[0]['end_reason']}", file=sys.stderr)
            return code
    return 0
