"""``reconvla-ur5 report DIR``: markdown + CSV tables, PNG plots and the per-trial data of a
campaign (:mod:`reconvla_ur5.campaign.report`); ``report --all``: every shipped campaign under
docs/results rebuilt from its per-trial data, and docs/results.md's generated blocks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.campaign.claims import CLAIMS_TOML, load_suite
from reconvla_ur5.campaign.report import build_report
from reconvla_ur5.campaign.spec import TABLES
from reconvla_ur5.campaign.suite import report_suite
from reconvla_ur5.files import REPO_ROOT, shown_path


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="reconvla-ur5 report", description=__doc__.split("\n\n")[0])
    parser.add_argument("dir", type=Path, nargs="?", help="campaign folder (`reconvla-ur5 campaign --out DIR`) or a "
                                                          "shipped results folder (docs/results/NAME)")
    parser.add_argument("--all", action="store_true", help="rebuild every campaign of --claims under --results and "
                                                           "the generated blocks of --doc")
    parser.add_argument("--out", type=Path, help="report folder (default DIR/report; a shipped folder: itself)")
    parser.add_argument("--tables", help=f"comma-separated subset of {','.join(TABLES)} (default: the spec's)")
    parser.add_argument("--holdout", type=Path, help="the campaign whose trials judge the threshold out of sample "
                                                     "(default: the spec's holdout beside DIR)")
    parser.add_argument("--claims", type=Path, default=CLAIMS_TOML, help="with --all (default campaigns/claims.toml)")
    parser.add_argument("--results", type=Path, default=REPO_ROOT / "docs" / "results", help="with --all")
    parser.add_argument("--doc", type=Path, default=REPO_ROOT / "docs" / "results.md", help="with --all")
    args = parser.parse_args(argv)
    tables = tuple(t.strip() for t in args.tables.split(",") if t.strip()) if args.tables else None
    try:
        if args.all == (args.dir is not None):
            raise ValueError("give a campaign folder DIR or --all, not both")
        if args.all:
            report_suite(load_suite(args.claims), args.results, args.doc)
            return 0
        out = build_report(args.dir, args.out, tables, args.holdout)
    except (ValueError, OSError) as err:  # OSError: FileNotFoundError, a name too long
        print(f"reconvla-ur5 report: {err}", file=sys.stderr)
        return 2
    print(f"report: {shown_path(out / 'report.md')}")
    return 0
