"""``reconvla-ur5 demo``: the main job on its embedded default.

One episode of a move-near task on the MuJoCo twin, with the shipped sim policy
(``checkpoints/sim``) and the sim cell's calibration (``calibration/sim``), in ``cqr`` mode
with the SMD gate on: a progress display while it runs, then a short summary (success,
steps, halts, the CQR bound and SMD ranges, per-step timing) and ``OUT/summary.json`` plus
the episode under ``OUT/episodes/`` (``--out``, default ``out/demo``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.control.episode import describe, run_episodes
from reconvla_ur5.jobs.run import Progress, operator_for

MOVE_NEAR_TASKS = ("wipes_near_red_cup", "red_container_near_blue_bin")
DEFAULT_SEED = 1200


def main(argv: list[str]) -> int:
    from reconvla_ur5.control.build import judged_by_operator
    from reconvla_ur5.control.config import DEFAULT_CONFIG, load_config

    parser = argparse.ArgumentParser(prog="reconvla-ur5 demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    # A scene the policy never saw (its demonstrations used seeds 0-149); README: how many of
    # the seeds from here on succeed.
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="scene layout and policy noise seed")
    parser.add_argument("--task", choices=MOVE_NEAR_TASKS, default=MOVE_NEAR_TASKS[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="loop configuration (TOML)")
    parser.add_argument("--max-steps", type=int, help="stop earlier than the task's limit (a quick look)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config).replace("reliability", mode="cqr")
        if judged_by_operator(cfg):
            raise ValueError(f"{cfg.source}: [robot] kind: the demo runs on the twin; use `reconvla-ur5 run` "
                             f"for a UR5")
        summary = run_episodes(cfg, task_name=args.task, condition="standard", episodes=1, seed=args.seed,
                               out=args.out, max_steps=args.max_steps, operator=operator_for(cfg),
                               progress=None if args.quiet else Progress, command="demo")
    except (ValueError, FileNotFoundError) as err:
        print(f"reconvla-ur5 demo: {err}", file=sys.stderr)
        return 2
    print(describe(summary))
    print(f"summary: {args.out / 'summary.json'}; steps: {summary['episodes'][0]['episode_dir']}/steps.jsonl")
    return 0
