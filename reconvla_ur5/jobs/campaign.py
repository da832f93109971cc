"""``reconvla-ur5 campaign``: a trial campaign (a spec file) on the twin, resumable
(:mod:`reconvla_ur5.campaign.runner`).

::

    reconvla-ur5 campaign --spec campaigns/action_selection.toml --out out/selection --workers 2
    reconvla-ur5 campaign --all --out data/campaigns --workers 2     # the five, reports, docs/results.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.campaign.claims import CLAIMS_TOML, load_suite
from reconvla_ur5.campaign.runner import BACKENDS, describe, run_campaign
from reconvla_ur5.campaign.spec import load_spec
from reconvla_ur5.campaign.suite import run_suite
from reconvla_ur5.files import REPO_ROOT

RESULTS_DIR, RESULTS_DOC = REPO_ROOT / "docs" / "results", REPO_ROOT / "docs" / "results.md"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="reconvla-ur5 campaign", description=__doc__.split("\n\n")[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--spec", type=Path, help="campaign spec (TOML; campaigns/*.toml)")
    what.add_argument("--all", action="store_true", help="every campaign of --claims, then their reports into "
                                                         "--results and the generated blocks of --doc")
    parser.add_argument("--out", type=Path, required=True, help="campaign folder (with --all: one per campaign in it)")
    parser.add_argument("--claims", type=Path, default=CLAIMS_TOML, help="with --all: the campaigns and claims "
                                                                          "(default campaigns/claims.toml)")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR, help="with --all: where the reports and "
                                                                           "per-trial data go (default docs/results)")
    parser.add_argument("--doc", type=Path, default=RESULTS_DOC, help="with --all: the results document whose "
                                                                       "generated blocks are rebuilt (default "
                                                                       "docs/results.md)")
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
        workers = args.workers if args.workers is not None or args.backend == "ray" else 1
        if args.all:
            if args.panel:
                raise ValueError("--panel watches one campaign: use it with --spec")
            run_suite(load_suite(args.claims), args.out, args.results, args.doc, resume=args.resume, workers=workers,
                      trials=args.trials_per_cell, progress=not args.quiet, backend=args.backend,
                      address=args.address)
            return 0
        spec = load_spec(args.spec)
        if args.trials_per_cell is not None:
            spec = spec.with_trials(args.trials_per_cell)
        if args.panel:
            return serve_campaign(args, spec, run_campaign, describe)
        if args.backend == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise ValueError("--backend ray needs Ray: pip install 'reconvla-ur5[ray]'") from None
        rows = run_campaign(spec, args.out, resume=args.resume, workers=workers, progress=not args.quiet,
                            backend=args.backend, address=args.address)
    except (ValueError, OSError) as err:  # OSError: FileNotFoundError, ConnectionError, a name too long
        print(f"reconvla-ur5 campaign: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"reconvla-ur5 campaign: interrupted; the finished trials are kept, continue with --resume "
              f"(--out {args.out})", file=sys.stderr)
        return 130
    print(describe(spec, rows))
    print(f"results: {args.out}  (report: reconvla-ur5 report {args.out})")
    return 0
