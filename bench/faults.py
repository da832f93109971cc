"""Fault injection counts: run every test of tests/faults N times, print injected / survived per
fault as a markdown table (docs/reliability.md, "Fault injection").

A fault *survived* when its test passed: the arm stopped within the bound, the process ended
within its bound with the documented exit code and one-line reason, and the record on disk
says what happened. The table adds the largest measured stop and exit times.

    .venv/bin/python bench/faults.py [--runs 3] [-k EXPR]
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="times each fault is injected")
    parser.add_argument("-k", default=None, help="pytest -k expression (a subset of the faults)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        junit, log = Path(tmp) / "junit.xml", Path(tmp) / "faults.jsonl"
        load_before = os.getloadavg()
        cmd = [sys.executable, "-m", "pytest", "-q", "tests/faults", "-m", "slow or not slow",
               f"--fault-runs={args.runs}", f"--junitxml={junit}"]
        if args.k:
            cmd += ["-k", args.k]
        env = dict(os.environ, FAULTS_LOG=str(log), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        started = datetime.datetime.now()
        subprocess.run(cmd, cwd=REPO, env=env, check=False)  # failures are counted, not raised
        minutes = (datetime.datetime.now() - started).total_seconds() / 60
        counts = collections.defaultdict(lambda: [0, 0])
        failures = collections.defaultdict(list)
        for case in ET.parse(junit).getroot().iter("testcase"):
            name = re.sub(r"run\d+-?", "", case.get("name")).replace("[]", "").replace("test_", "")
            if case.find("skipped") is not None:
                continue
            bad = case.find("failure") if case.find("failure") is not None else case.find("error")
            counts[name][0] += 1
            counts[name][1] += bad is None
            if bad is not None:
                failures[name].append((bad.get("message") or "").splitlines()[0][:160])
        measured = collections.defaultdict(lambda: collections.defaultdict(float))
        for line in log.read_text().splitlines() if log.exists() else []:
            row = json.loads(line)
            for key, value in row.items():
                if key != "fault":
                    measured[row["fault"]][key] = max(measured[row["fault"]][key], value)
    load_after = os.getloadavg()
    print(f"{started:%Y-%m-%d %H:%M}, {platform.node()} ({os.cpu_count()} cores), load average "
          f"{load_before[0]:.1f} before / {load_after[0]:.1f} after, {minutes:.1f} min, {args.runs} run(s) per fault\n")
    print("| fault (test) | injected | survived |\n|---|---:|---:|")
    for name, (injected, survived) in sorted(counts.items()):
        print(f"| {name} | {injected} | {survived} |")
    print("\n| measured (largest over the runs) | commanded stop s | stop s | exit s |\n|---|---:|---:|---:|")
    for fault, values in sorted(measured.items()):
        stop = max((v for k, v in values.items() if k.startswith("stop")), default=None)
        command = values.get("command_stop_s")
        print(f"| {fault} | {'' if command is None else f'{command:.3f}'} | {'' if stop is None else f'{stop:.2f}'} | "
              f"{'' if 'exit_s' not in values else format(values['exit_s'], '.1f')} |")
    for name, messages in sorted(failures.items()):
        print(f"\nnot survived: {name}: " + " | ".join(messages))
    return 0 if all(i == s for i, s in counts.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
