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
import sys
from pathlib import Path

from reconvla_ur5.control.episode import describe, run_episodes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from reconvla_ur5.control.config import DEFAULT_CONFIG, ON_HALT, ROBOT_KINDS
    from reconvla_ur5.reliability.selection import MODES
    from reconvla_ur5.robot.safety import MODES as SAFETY_MODES

    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="loop configuration (TOML)")
    parser.add_argument("--task", default="wipes_near_red_cup", help="task name (tasks/*.toml)")
    parser.add_argument("--condition", default="standard", help="shift condition (tasks/conditions.toml)")
    parser.add_argument("--mode", choices=MODES, help="selection mode")
    parser.add_argument("--k", type=int, help="candidates per decision")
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
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    try:
        if args.panel:
            check_panel_arguments(args)  # a bad bind is refused before anything loads or binds
            cfg = config_from_args(args)

            def start(run_cfg, settings, channel, out):
                report(run_episodes(run_cfg, task_name=settings.task, condition=settings.condition,
                                    episodes=settings.episodes, seed=settings.seed, out=out, max_steps=args.max_steps,
                                    operator=channel, progress=None if args.quiet else Progress), out)

            return serve_run(args, cfg, start)
        cfg = config_from_args(args)
        summary = run_episodes(cfg, task_name=args.task, condition=args.condition, episodes=args.episodes,
                               seed=args.seed, out=args.out, max_steps=args.max_steps, operator=operator_for(cfg),
                               progress=None if args.quiet else Progress)
    except (ValueError, FileNotFoundError, ConnectionError) as err:
        print(f"reconvla-ur5 run: {err}", file=sys.stderr)
        return 2
    report(summary, args.out)
    return 0
