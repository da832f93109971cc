"""``reconvla-ur5 campaign``: a trial campaign (a spec file) on the twin, resumable
(:mod:`reconvla_ur5.campaign.runner`).

::

    reconvla-ur5 campaign --spec campaigns/action_selection.toml --out out/selection --workers 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.campaign.runner import describe, run_campaign
from reconvla_ur5.campaign.spec import load_spec


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="reconvla-ur5 campaign", description=__doc__.split("\n\n")[0])
    parser.add_argument("--spec", type=Path, required=True, help="campaign spec (TOML; campaigns/*.toml)")
    parser.add_argument("--out", type=Path, required=True, help="campaign folder")
    parser.add_argument("--resume", action="store_true", help="continue the campaign in --out")
    parser.add_argument("--workers", type=int, default=1, help="trials in parallel (processes)")
    parser.add_argument("--trials-per-cell", type=int, help="override the spec's trials (a reduced campaign)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    from reconvla_ur5.jobs.with_panel import (
        add_panel_arguments,
        check_panel_arguments,
        serve_campaign,
    )

    add_panel_arguments(parser, labels=False)
    args = parser.parse_args(argv)
    try:
        if args.panel:
            check_panel_arguments(args)  # a bad bind is refused before anything loads or binds
        spec = load_spec(args.spec)
        if args.trials_per_cell is not None:
            spec = spec.with_trials(args.trials_per_cell)
        if args.panel:
            return serve_campaign(args, spec, run_campaign, describe)
        rows = run_campaign(spec, args.out, resume=args.resume, workers=args.workers, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as err:
        print(f"reconvla-ur5 campaign: {err}", file=sys.stderr)
        return 2
    print(describe(spec, rows))
    print(f"results: {args.out}  (report: reconvla-ur5 report {args.out})")
    return 0
