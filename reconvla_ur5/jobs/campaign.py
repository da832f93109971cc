"""``reconvla-ur5 campaign``: a trial campaign (a spec file) on the twin, resumable
(:mod:`reconvla_ur5.campaign.runner`).

::

    reconvla-ur5 campaign --spec campaigns/action_selection.toml --out out/selection --workers 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.campaign.runner import BACKENDS, describe, run_campaign
from reconvla_ur5.campaign.spec import load_spec


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="reconvla-ur5 campaign", description=__doc__.split("\n\n")[0])
    parser.add_argument("--spec", type=Path, required=True, help="campaign spec (TOML; campaigns/*.toml)")
    parser.add_argument("--out", type=Path, required=True, help="campaign folder")
    parser.add_argument("--resume", action="store_true", help="continue the campaign in --out")
    parser.add_argument("--workers", type=int, help="trials in parallel: processes (local, default 1) or actors "
                                                       "(ray, default one per cluster CPU)")
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="local: this machine's processes; ray: a Ray cluster (the reconvla-ur5[ray] extra)")
    parser.add_argument("--address", help="Ray cluster to join (auto, ray://HOST:10001, HOST:6379; default: start a "
                                          "local one) — with --backend ray")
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
            if args.backend != "local":
                raise ValueError("--panel watches one trial at a time on this machine: use it without --backend ray")
        spec = load_spec(args.spec)
        if args.trials_per_cell is not None:
            spec = spec.with_trials(args.trials_per_cell)
        if args.panel:
            return serve_campaign(args, spec, run_campaign, describe)
        workers = args.workers if args.workers is not None or args.backend == "ray" else 1
        if args.backend == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise ValueError("--backend ray needs Ray: pip install 'reconvla-ur5[ray]'") from None
        rows = run_campaign(spec, args.out, resume=args.resume, workers=workers, progress=not args.quiet,
                            backend=args.backend, address=args.address)
    except (ValueError, FileNotFoundError, ConnectionError) as err:
        print(f"reconvla-ur5 campaign: {err}", file=sys.stderr)
        return 2
    print(describe(spec, rows))
    print(f"results: {args.out}  (report: reconvla-ur5 report {args.out})")
    return 0
