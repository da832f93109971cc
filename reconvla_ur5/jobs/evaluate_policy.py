"""``reconvla-ur5 evaluate-policy``: closed-loop success of policy checkpoints on held-out twin
scenes; keep the best (:mod:`reconvla_ur5.campaign.policy_eval`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.campaign.policy_eval import describe, evaluate, keep_best


def main(argv: list[str]) -> int:
    from reconvla_ur5.control.config import DEFAULT_CONFIG
    from reconvla_ur5.envs.tasks import demonstrated_task_names
    from reconvla_ur5.reliability.selection import MODES

    p = argparse.ArgumentParser(prog="reconvla-ur5 evaluate-policy", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, nargs="+", required=True, help="checkpoint folder(s)")
    p.add_argument("--task", default="all", help="a task name or 'all' (the four demonstrated tasks)")
    p.add_argument("--episodes", type=int, default=30, help="episodes per task (seeds S .. S+N-1)")
    p.add_argument("--seed", type=int, default=1000, help="first scene seed S (held out from the demonstrations)")
    p.add_argument("--mode", choices=MODES, default="default", help="selection mode")
    p.add_argument("--k", type=int, help="candidates per decision (default: the config's)")
    p.add_argument("--actions-per-decision", type=int, help="actions of a chunk run per decision (default: config)")
    p.add_argument("--max-steps", type=int, help="actions per episode (default: the task's max_steps)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="loop configuration of the cell")
    p.add_argument("--workers", type=int, default=1, help="episodes in parallel (processes)")
    p.add_argument("--out", type=Path, required=True, help="results folder")
    p.add_argument("--keep-best", type=Path, help="copy the most successful checkpoint here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    tasks = demonstrated_task_names() if args.task == "all" else [args.task]
    try:
        if args.task != "all" and args.task not in demonstrated_task_names():
            raise ValueError(f"--task: {args.task!r} is not one of all, {', '.join(demonstrated_task_names())}")
        for name in ("episodes", "workers", "max_steps"):
            if getattr(args, name) is not None and getattr(args, name) < 1:
                flag = name.replace("_", "-")
                raise ValueError(f"--{flag}: expected a positive integer, got {getattr(args, name)}")
        if args.seed < 0:
            raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
        results = evaluate(args.checkpoint, tasks, args.episodes, args.seed, args.out, config=args.config,
                           mode=args.mode, k=args.k, actions_per_decision=args.actions_per_decision,
                           max_steps=args.max_steps, workers=args.workers, progress=not args.quiet)
        print(describe(results))
        if args.keep_best:
            best = keep_best(args.checkpoint, results, args.keep_best)
            print(f"evaluate-policy: kept {best.name} as {args.keep_best}")
    except (ValueError, FileNotFoundError) as err:
        print(f"evaluate-policy: {err}", file=sys.stderr)
        return 2
    return 0
