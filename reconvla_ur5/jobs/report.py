"""``reconvla-ur5 report DIR``: markdown + CSV tables and PNG plots of a campaign folder
(:mod:`reconvla_ur5.campaign.report`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from reconvla_ur5.campaign.report import build_report
from reconvla_ur5.campaign.spec import TABLES


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="reconvla-ur5 report", description=__doc__.split("\n\n")[0])
    parser.add_argument("dir", type=Path, help="campaign folder (`reconvla-ur5 campaign --out DIR`)")
    parser.add_argument("--out", type=Path, help="report folder (default DIR/report)")
    parser.add_argument("--tables", help=f"comma-separated subset of {','.join(TABLES)} (default: the spec's)")
    args = parser.parse_args(argv)
    tables = tuple(t.strip() for t in args.tables.split(",") if t.strip()) if args.tables else None
    try:
        out = build_report(args.dir, args.out, tables)
    except (ValueError, FileNotFoundError) as err:
        print(f"reconvla-ur5 report: {err}", file=sys.stderr)
        return 2
    print(f"report: {out / 'report.md'}")
    return 0
