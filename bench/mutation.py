"""Mutation testing of the statistics and safety core: the mutation score per module.

    .venv/bin/pip install -e .[test,mutation]
    .venv/bin/python bench/mutation.py --run [--max-children 2] [PATTERN ...]
    .venv/bin/python bench/mutation.py            # the table of the last run, no new run
    .venv/bin/python bench/mutation.py --try MUTANT tests/reliability/test_cqr.py [-k ...]

``--run`` starts ``mutmut run`` with the ``[tool.mutmut]`` settings of pyproject.toml (the
files mutated and the tests run against them) on the mutant names matching PATTERN (fnmatch,
default: every configured module); mutmut keeps its results in ``mutants/`` and resumes them,
so a run cut off goes on where it stopped. Then it prints, per module, the mutants and how
they ended: killed (a test failed or timed out), survived, no test reached them, and the
survivors judged equivalent in ``bench/mutation_equivalent.toml`` (each with its reason).

The score is killed / (mutants − equivalent): a survivor not listed as equivalent counts
against it, and so does a mutant no test reached. An equivalent entry whose mutant is now
killed, or no longer exists (the code changed), is reported as stale. ``--survivors`` lists
the survivors not judged equivalent, each with ``mutmut show`` 's diff. ``--try`` runs the
given pytest arguments against one mutant (this checkout's tests copied into ``mutants/`` first),
to see a new test kill it without a whole run.
"""

from __future__ import annotations

import argparse
import collections
import fnmatch
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EQUIVALENT = ROOT / "bench" / "mutation_equivalent.toml"
# The loop's gate and halt path and the report's statistics: the functions that decide when the
# arm stops and what a campaign concludes (the rest of those modules is plumbing and formatting).
LOOP_GATE = ("gate", "_halt_and_ask", "_on_watchdog", "_operator_stop", "_wait_for_operator", "_raise_if_interrupted")
REPORT_STATS = ("_rate", "pairs", "paired_test", "_versus_default", "success_table", "score_vectors",
                "metrics_table", "_episode_max", "_judged", "threshold_analysis", "shift_table", "coverage_table",
                "edge_table")
DEFAULT_PATTERNS = ("reconvla_ur5.reliability*", "reconvla_ur5.robot.safety*",
                    *(f"reconvla_ur5.control.loop.xǁControlLoopǁ{f}__mutmut_*" for f in LOOP_GATE),
                    *(f"reconvla_ur5.campaign.report.x_{f}__mutmut_*" for f in REPORT_STATS))
KILLED = {1, 3, 36, 24, -24, 152, 255, -9, -11, 37}  # test failure, pytest error, timeout, crash, type check
SURVIVED, NO_TESTS = {0}, {5, 33}


def results() -> dict[str, int | None]:
    """Every mutant's exit code from mutmut's ``mutants/**.meta`` files (None: not run yet)."""
    codes = {}
    for meta in sorted((ROOT / "mutants").rglob("*.py.meta")):
        codes.update(json.loads(meta.read_text())["exit_code_by_key"])
    return codes


def module_of(mutant: str) -> str:
    """``reconvla_ur5.reliability.cqr.x_fit__mutmut_3`` → ``reconvla_ur5.reliability.cqr``."""
    return mutant.rsplit(".", 1)[0]


def equivalents() -> dict[str, dict]:
    entries = tomllib.loads(EQUIVALENT.read_text()).get("equivalent", []) if EQUIVALENT.exists() else []
    return {e["mutant"]: e for e in entries}


def table(codes: dict[str, int | None], equivalent: dict[str, dict]) -> tuple[list[str], list[str], list[str]]:
    """The markdown rows per module, the survivors not judged equivalent, and stale entries."""
    by_module = collections.defaultdict(collections.Counter)
    survivors = []
    for name, code in codes.items():
        row = by_module[module_of(name)]
        row["mutants"] += 1
        if code is None:
            row["not run"] += 1
        elif code in KILLED:
            row["killed"] += 1
        elif name in equivalent:
            row["equivalent"] += 1
        elif code in SURVIVED or code in NO_TESTS:
            row["survived" if code in SURVIVED else "no test"] += 1
            survivors.append(name)
        else:
            row["other"] += 1
    stale = [f"{name}: {'killed now' if codes[name] in KILLED else 'not run'}" if name in codes
             else f"{name}: no such mutant (the code changed)" for name in equivalent
             if name not in codes or codes[name] in KILLED or codes[name] is None]
    rows = ["| module | mutants | killed | survived | no test | equivalent | not run | score |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for module, row in sorted(by_module.items()):
        judged = row["mutants"] - row["equivalent"] - row["not run"]
        score = f"{100 * row['killed'] / judged:.1f} %" if judged else "–"
        rows.append(f"| `{module}` | {row['mutants']} | {row['killed']} | {row['survived']} | {row['no test']} | "
                    f"{row['equivalent']} | {row['not run']} | {score} |")
    return rows, survivors, stale


def try_mutant(mutant: str, pytest_args: list[str]) -> int:
    """Run ``pytest_args`` in ``mutants/`` with ``mutant`` switched on (mutmut's trampolines read
    ``MUTANT_UNDER_TEST``); exit 0 when a test killed it."""
    import shutil

    if not (ROOT / "mutants" / "reconvla_ur5").is_dir():
        print("bench/mutation.py: no mutants/ yet; run with --run first", file=sys.stderr)
        return 2
    shutil.copytree(ROOT / "tests", ROOT / "mutants" / "tests", dirs_exist_ok=True)
    env = {**os.environ, "MUTANT_UNDER_TEST": mutant, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    code = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:faulthandler", *pytest_args],
                          cwd=ROOT / "mutants", env=env, check=False).returncode
    print(f"{mutant}: {'killed' if code == 1 else 'survived' if code == 0 else f'pytest exit {code}'}")
    return 0 if code == 1 else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("patterns", nargs="*", help="mutant names (fnmatch); default: the modules and functions above")
    parser.add_argument("--run", action="store_true", help="run mutmut first (resumes mutants/)")
    parser.add_argument("--max-children", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--survivors", action="store_true", help="print each unjudged survivor's diff")
    parser.add_argument("--try", dest="try_mutant", metavar="MUTANT",
                        help="run the pytest arguments given as PATTERN ... against this mutant")
    args = parser.parse_args(argv)
    if args.try_mutant:
        return try_mutant(args.try_mutant, args.patterns)
    if args.run:
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        mutmut = Path(sys.executable).with_name("mutmut")
        subprocess.run([str(mutmut), "run", "--max-children", str(args.max_children),
                        *(args.patterns or DEFAULT_PATTERNS)], cwd=ROOT, env=env, check=False)
    codes = results()
    if not codes:
        print("bench/mutation.py: no mutmut results in mutants/; run with --run", file=sys.stderr)
        return 2
    patterns = args.patterns or DEFAULT_PATTERNS
    codes = {k: v for k, v in codes.items() if any(fnmatch.fnmatch(k, p) for p in patterns)}
    rows, survivors, stale = table(codes, {k: v for k, v in equivalents().items()
                                           if any(fnmatch.fnmatch(k, p) for p in patterns)})
    print("\n".join(rows))
    for line in stale:
        print(f"stale equivalent entry: {line}")
    print(f"{len(survivors)} survivors not judged equivalent")
    for name in survivors:
        if args.survivors:
            diff = subprocess.run([str(Path(sys.executable).with_name("mutmut")), "show", name], cwd=ROOT,
                                  capture_output=True, text=True, check=False).stdout
            print(f"\n## {name}\n{diff.strip()}")
        else:
            print(f"  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
