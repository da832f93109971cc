"""Benchmark start-up: launch → first control step of ``reconvla-ur5 run``, and ``--help``.

    .venv/bin/python bench/startup.py [--runs 5] [--steps 3] [--old DIR] [--new DIR] \\
        [--env KEY=VALUE ...] [--out docs/bench-startup.md]

Old against new, side by side in one run: ``old`` is a checkout of ``HEAD`` (made here with
``git worktree add`` in a temporary folder and removed at the end, unless ``--old`` names one),
``new`` this working tree; both run with this Python (the same virtual environment), from
their own folder, so ``python -m reconvla_ur5.cli`` imports that folder's package. Runs
alternate old / new (new first on odd rounds), after one unmeasured warm-up of each (bytecode
caches, page cache); the figures are medians.

Measured per run, wall clock from just before the process is launched:

- ``reconvla-ur5 --help`` and ``reconvla-ur5 run --help`` to exit (the second imports what
  ``run``'s options need);
- ``reconvla-ur5 run --episodes 1 --max-steps N`` on the default configuration (the twin, the
  shipped sim policy, cqr mode): until the first line of ``steps.jsonl`` is written (the first
  step done; the file is polled every 5 ms) and the process's CPU time by then (``/proc``; less
  sensitive to other load than wall time), that step's own duration (its ``timings_ms.step``),
  and until the process exits.

Then one ``python -X importtime`` run of the same ``run`` command per tree: import time by
top-level package (self times summed; ``-X importtime`` inflates them, compare rows).
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from importlib.metadata import version
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLL_S = 0.005
RUN_TIMEOUT_S = 300.0


def _env(extra: dict[str, str]) -> dict[str, str]:
    env = dict(os.environ, **extra)
    env.pop("PYTHONPATH", None)  # the tree's own package, from its folder, nothing else
    env.setdefault("MUJOCO_GL", "egl")
    return env


def time_help(tree: Path, args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "reconvla_ur5.cli", *args], cwd=tree, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def cpu_s(pid: int) -> float:
    """CPU time (user + system, all threads) a running process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def time_run(tree: Path, steps: int, env: dict) -> dict:
    """Launch → first ``steps.jsonl`` line (wall and the process's CPU), the first step's own
    time, launch → exit (s)."""
    out = Path(tempfile.mkdtemp(prefix="startup-run-"))
    try:
        cmd = [sys.executable, "-m", "reconvla_ur5.cli", "run", "--episodes", "1", "--max-steps", str(steps),
               "--out", str(out)]
        with open(out / "stderr.txt", "wb") as err:
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=err)
            first = record = cpu = None
            while first is None and proc.poll() is None:
                for path in out.glob("episodes/*/steps.jsonl"):
                    line = path.read_bytes().split(b"\n", 1)
                    if len(line) == 2:
                        first, cpu, record = time.perf_counter() - t0, cpu_s(proc.pid), json.loads(line[0])
                time.sleep(POLL_S)
            proc.wait(timeout=RUN_TIMEOUT_S)
            exit_s = time.perf_counter() - t0
        if proc.returncode != 0 or first is None:
            raise RuntimeError(f"{tree}: run exited {proc.returncode} before a step; stderr:\n"
                               + (out / "stderr.txt").read_text()[-2000:])
        return {"first_step_s": first, "first_step_cpu_s": cpu, "step_s": record["timings_ms"]["step"] / 1000,
                "exit_s": exit_s}
    finally:
        shutil.rmtree(out, ignore_errors=True)


def import_breakdown(tree: Path, steps: int, env: dict) -> tuple[dict[str, float], int]:
    """Self import time (s) by top-level package, and the number of modules, of one ``run``."""
    with tempfile.TemporaryDirectory(prefix="startup-imp-") as out:
        proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "reconvla_ur5.cli", "run", "--episodes",
                               "1", "--max-steps", str(steps), "--out", out, "--quiet"],
                              cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              check=True)
    by_package, modules = collections.Counter(), 0
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:"):
            continue
        self_us, _, name = line[len("import time:"):].split("|")
        if not self_us.strip().isdigit():
            continue  # the header line
        by_package[name.strip().split(".")[0]] += int(self_us) / 1e6
        modules += 1
    return dict(by_package), modules


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def _median(rows: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def report(args, trees: dict[str, Path], results: dict, breakdown: dict, loads: list, changed: list[str],
           head: str) -> str:
    rows = [("`reconvla-ur5 --help`, launch → exit", "help_s"),
            ("`reconvla-ur5 run --help`, launch → exit", "run_help_s"),
            ("`run`: launch → first step recorded", "first_step_s"),
            ("`run`: CPU time until then (user + system)", "first_step_cpu_s"),
            ("`run`: the first step itself", "step_s"),
            ("`run`: launch → first step starts", "before_step_s"),
            (f"`run` ({args.steps} steps): launch → exit", "exit_s")]
    env_note = (", with " + ", ".join(f"`{e}`" for e in args.env)) if args.env else ""
    lines = ["# Start-up benchmark (`bench/startup.py`)", "",
             f"{datetime.date.today().isoformat()}. Machine: {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, load average {loads[0][0]:.1f} / {loads[0][1]:.1f} / {loads[0][2]:.1f} "
             f"(1 / 5 / 15 min) at the start, {loads[1][0]:.1f} / {loads[1][1]:.1f} / {loads[1][2]:.1f} at the end "
             f"(a shared machine: compare the columns of one run, not runs). Python {platform.python_version()}, "
             f"torch {version('torch')}, MuJoCo {version('mujoco')}. Command: `.venv/bin/python bench/startup.py "
             f"--runs {args.runs} --steps {args.steps}" + "".join(f" --env {e}" for e in args.env) + "`.", "",
             (f"Old: `HEAD` ({head}) in a temporary `git worktree`" if args.old is None else f"Old: `{trees['old']}`")
             + ("; new: this working tree" if trees["new"] == ROOT else f"; new: `{trees['new']}`")
             + (f", which differs from `HEAD` in {', '.join(f'`{c}`' for c in changed)}" if changed else "")
             + f"{env_note}. Same virtual environment, {args.runs} runs of each, alternated, after one warm-up "
             f"each; `run` is the default configuration (`configs/sim.toml`: the twin, the shipped compact sim "
             f"policy, cqr, K = 10), `--episodes 1 --max-steps {args.steps}`. \"First step recorded\" is when the "
             "first line of `steps.jsonl` appears; \"starts\" subtracts that step's own `timings_ms.step`.", "",
             "## Medians (s)", "",
             "| from launch | old | new | new / old | old runs | new runs |", "|---|---:|---:|---:|---|---|"]
    for label, key in rows:
        old, new = _median(results["old"], key), _median(results["new"], key)
        runs = {side: ", ".join(f"{r[key]:.2f}" for r in results[side]) for side in ("old", "new")}
        lines.append(f"| {label} | {old:.2f} | {new:.2f} | {new / old:.2f} | {runs['old']} | {runs['new']} |")
    lines += ["", "## Import time of one `run` by top-level package (`-X importtime`, self times, s)", "",
              f"Modules imported: old {breakdown['old'][1]}, new {breakdown['new'][1]}. Packages above 0.02 s in "
              "either tree; `-X importtime` adds its own overhead, so these sum to more than the wall-clock "
              "figures above.", "", "| package | old | new |", "|---|---:|---:|"]
    old_b, new_b = breakdown["old"][0], breakdown["new"][0]
    for name in sorted(set(old_b) | set(new_b), key=lambda n: -max(old_b.get(n, 0), new_b.get(n, 0))):
        if max(old_b.get(name, 0), new_b.get(name, 0)) >= 0.02:
            lines.append(f"| {name} | {old_b.get(name, 0):.2f} | {new_b.get(name, 0):.2f} |")
    lines += [f"| all | {sum(old_b.values()):.2f} | {sum(new_b.values()):.2f} |", "",
              "Timings depend on the machine's load; they are not asserted by any test.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="measured runs of each tree")
    parser.add_argument("--steps", type=int, default=3, help="--max-steps of the measured run")
    parser.add_argument("--old", type=Path, help="the old tree (default: HEAD in a temporary git worktree)")
    parser.add_argument("--new", type=Path, default=ROOT, help="the new tree (default: this working tree)")
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="set in both trees' environment (repeatable)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "bench-startup.md")
    args = parser.parse_args(argv)
    env = _env(dict(e.split("=", 1) for e in args.env))
    head = git("rev-parse", "--short", "HEAD")
    changed = sorted({line.split(maxsplit=1)[1] for line in git("status", "--porcelain", "--", "reconvla_ur5",
                                                                  cwd=args.new).splitlines() if line.endswith(".py")})
    worktree = None
    if args.old is None:
        worktree = Path(tempfile.mkdtemp(prefix="startup-old-")) / "tree"
        git("worktree", "add", "--detach", str(worktree), "HEAD")
    trees = {"old": (args.old or worktree).resolve(), "new": args.new.resolve()}
    loads = [os.getloadavg()]
    try:
        for side, tree in trees.items():  # warm-up: bytecode and page caches
            time_run(tree, 1, env)
        results = {"old": [], "new": []}
        for i in range(args.runs):
            for side in (("old", "new") if i % 2 == 0 else ("new", "old")):
                row = {"help_s": time_help(trees[side], ["--help"], env),
                       "run_help_s": time_help(trees[side], ["run", "--help"], env),
                       **time_run(trees[side], args.steps, env)}
                row["before_step_s"] = row["first_step_s"] - row["step_s"]
                results[side].append(row)
                print(f"run {i + 1}/{args.runs} {side}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()),
                      flush=True)
        breakdown = {side: import_breakdown(tree, 1, env) for side, tree in trees.items()}
        loads.append(os.getloadavg())
    finally:
        if worktree is not None:
            git("worktree", "remove", "--force", str(worktree))
            shutil.rmtree(worktree.parent, ignore_errors=True)
    text = report(args, trees, results, breakdown, loads, changed, head)
    from reconvla_ur5.files import write_text_atomic

    write_text_atomic(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
