"""``reconvla-ur5 record-demos``: scripted-expert demonstrations on the twin as a LeRobotDataset v3
(the recording itself is :mod:`reconvla_ur5.envs.demos`).

::

    reconvla-ur5 record-demos --task all --condition standard --episodes 50 --seed 0 --out DIR
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.conditions import condition_names, load_condition
from reconvla_ur5.envs.demos import ExecutionNoise, record
from reconvla_ur5.envs.tasks import Task, demonstrated_task_names, load_task, task_names


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="reconvla-ur5 record-demos",
                                description="Record scripted-expert demonstrations on the twin (LeRobotDataset v3).")
    p.add_argument("--task", required=True, help=f"a task name or 'all' ({', '.join(demonstrated_task_names())})")
    p.add_argument("--condition", default="standard", help=f"one of {', '.join(condition_names())}")
    p.add_argument("--episodes", type=int, required=True, help="episodes attempted per task (seeds S .. S+N-1)")
    p.add_argument("--seed", type=int, default=0, help="first seed S")
    p.add_argument("--out", type=Path, required=True, help="output folder (the dataset root); must not exist")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output of this command")
    d = ExecutionNoise()
    p.add_argument("--noise-pos-m", type=float, default=d.pos_std_m,
                   help="DART: std of the executed target's position offset at full level (m; 0 = none)")
    p.add_argument("--noise-yaw-rad", type=float, default=d.yaw_std_rad,
                   help="DART: std of the executed target's yaw offset at full level (rad; 0 = none)")
    p.add_argument("--noise-correlation", type=float, default=d.correlation,
                   help="AR(1) coefficient of the offsets from one decision to the next")
    p.add_argument("--start-jitter-rad", type=float, default=d.start_jitter_rad,
                   help="perturb the start pose's joints by up to this much (rad; 0 = home)")
    p.add_argument("--slip-fraction", type=float, default=d.slip_fraction,
                   help="share of episodes whose first grasp is made to slip, so the re-grasp is recorded")
    return p.parse_args(argv)


def noise_of(args: argparse.Namespace) -> ExecutionNoise:
    return ExecutionNoise(pos_std_m=args.noise_pos_m, yaw_std_rad=args.noise_yaw_rad,
                          correlation=args.noise_correlation, start_jitter_rad=args.start_jitter_rad,
                          slip_fraction=args.slip_fraction)


def _check_args(args: argparse.Namespace) -> list[Task]:
    if args.task == "all":
        tasks = [load_task(n) for n in demonstrated_task_names()]
    else:
        if args.task not in task_names():
            raise ValueError(f"--task: unknown task {args.task!r}; valid: all, {', '.join(task_names())}")
        tasks = [load_task(args.task)]
        if not tasks[0].demonstrate:
            raise ValueError(f"--task: {args.task!r} has no expert (demonstrate = false in {tasks[0].path}); "
                             f"demonstrable: {', '.join(demonstrated_task_names())}")
    try:
        load_condition(args.condition)
    except ValueError as e:
        raise ValueError(f"--condition: {e}") from None
    if args.episodes < 1:
        raise ValueError(f"--episodes: expected a positive integer, got {args.episodes}")
    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    try:
        noise_of(args)
    except ValueError as e:
        raise ValueError(f"--noise-*/--start-jitter-rad: {e}") from None
    out: Path = args.out
    if out.exists():
        if not args.overwrite:
            raise ValueError(f"--out: {out} exists; pass --overwrite to replace it")
        if not (out / "summary.json").is_file():
            raise ValueError(f"--out: {out} exists and is not an output of record-demos (no summary.json); "
                             "refusing to replace it")
    return tasks


def main(argv: list[str]) -> int:
    args = _parse(argv)
    try:
        tasks = _check_args(args)
    except ValueError as e:
        print(f"record-demos: {e}", file=sys.stderr)
        return 2
    command = "reconvla-ur5 record-demos " + " ".join(argv)
    summary = record(load_config(), tasks, args.condition, args.episodes, args.seed, args.out, command=command,
                     log=lambda m: print(m, file=sys.stderr, flush=True), noise=noise_of(args))
    for name, t in summary["tasks"].items():
        print(f"{name}: {t['succeeded']}/{t['attempted']} succeeded ({100 * t['success_rate']:.0f}%), {t['wall_s']} s")
    print(f"{summary['recorded_episodes']} episodes ({summary['recorded_frames']} frames) in {args.out}, "
          f"{summary['wall_s']} s ({summary['episodes_per_minute']} episodes/min)")
    if summary["recorded_episodes"] == 0:
        print("record-demos: no episode succeeded; the dataset is empty", file=sys.stderr)
        return 1
    return 0
