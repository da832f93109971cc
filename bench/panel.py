"""Benchmark the operator panel's cost to the loop: the decision period with a browser page connected and without.

    .venv/bin/python bench/panel.py                      # print the figures
    .venv/bin/python bench/panel.py --write              # and write docs/bench-panel.md
    .venv/bin/python bench/panel.py --rounds 5 --steps 60 --seed 3   # 20 episodes of 60 steps

One panel (``panel.server.Panel``: its page process, viser) over the shipped sim cell
(``configs/sim.toml``: the twin on its sim clock, the compact sim policy, cqr) with the SMD
gate off, so that no halt ends an episode early. Each Start runs the same episode
(``wipes_near_red_cup``, standard, one seed, ``--steps`` decisions) through ``run_episodes``,
as ``reconvla-ur5 run --panel`` does. The episodes run without and with a headless chromium
page connected (Debian's, software WebGL, driven by Playwright; 640×480 at half resolution,
as in ``tests/panel``), in the order ABBA ABBA … (drift of the machine's load hits both
alike), after one unmeasured episode with the page. "Without" is the same tab on
``about:blank``: the page has no client; the robot process sends its snapshots either way.

The sim clock and the fixed seed make the episodes identical (same actions every run;
checked), so step *i* does the same work in every run: each step's wall-clock period (from
the previous step's record to this one's, on the loop's thread) and the loop thread's CPU
time are taken as the median over the runs of a phase, and the figure is the median of the
step-by-step ratios with / without, for all runs and for the settled ones (see "switch" in
the figures page). Nothing here is asserted by a test.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "bench-panel.md"
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # the test harness: tests/support
from support.browser import CHROMIUM, launch_chromium

from reconvla_ur5.control.config import DEFAULT_CONFIG, load_config
from reconvla_ur5.control.episode import run_episodes
from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.files import write_text_atomic
from reconvla_ur5.panel.protocol import Choices, RunSettings
from reconvla_ur5.panel.server import Panel

TASK, CONDITION = "wipes_near_red_cup", "standard"
CONNECT_TIMEOUT_S, RUN_TIMEOUT_S = 120.0, 300.0
SETTLE_MS = 2000  # after a connect: the page's first load and scene build are not the steady state


class Bench:
    """The panel, its episodes, and per-step stamps ``(record, perf_counter, thread_time)``
    taken on the loop's thread."""

    def __init__(self, cfg, out: Path, steps: int):
        self.channel, self.stamps, self.runs = OperatorChannel(), [], []
        self.channel.subscribe(lambda r: self.stamps.append((r, time.perf_counter(), time.thread_time())))
        folders = (out / f"run{i}" for i in itertools.count())

        def start_run(s: RunSettings):
            run_episodes(cfg, task_name=s.task, condition=s.condition, episodes=1, seed=s.seed, out=next(folders),
                         max_steps=steps, operator=self.channel)

        self.panel = Panel(self.channel, settings=RunSettings(task=TASK, condition=CONDITION, k=cfg.reliability.k),
                           start_run=start_run, choices=Choices((TASK,), (CONDITION,)), port=0).start()

    def wait(self, predicate, what: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise RuntimeError(f"bench/panel.py: timed out waiting for {what}")
            time.sleep(0.05)

    def episode(self, settings: RunSettings, phase: str) -> dict:
        first = len(self.stamps)
        self.panel.start_run_now(settings)
        if not self.panel.wait_for_run(RUN_TIMEOUT_S):
            raise RuntimeError("bench/panel.py: the episode did not end")
        if self.panel.run_error:
            raise RuntimeError(f"bench/panel.py: the episode failed: {self.panel.run_error}")
        rows = self.stamps[first:]
        return {"phase": phase, "clients": self.panel.client_count, "actions": [r.action for r, _, _ in rows],
                "period_s": np.diff([w for _, w, _ in rows]), "cpu_s": np.diff([c for _, _, c in rows]),
                "step_ms": np.array([r.timings_ms.get("step", np.nan) for r, _, _ in rows[1:]]),
                "episode_s": rows[-1][1] - rows[0][1]}


def measure(args) -> tuple[dict, dict]:
    from playwright.sync_api import sync_playwright

    cfg = load_config(args.config).replace("reliability", smd_gate=False, k=args.k)
    settings = RunSettings(task=TASK, condition=CONDITION, k=args.k, episodes=1, seed=args.seed)
    frames = [0]
    with tempfile.TemporaryDirectory(prefix="bench-panel-") as tmp, sync_playwright() as pw:
        bench = Bench(cfg, Path(tmp), args.steps)
        ctx = launch_chromium(pw, str(Path(tmp) / "profile"), viewport={"width": 640, "height": 480})
        try:
            page = ctx.new_page()
            page.on("websocket", lambda ws: ws.on("framereceived", lambda _: frames.__setitem__(0, frames[0] + 1)))

            def connect():
                page.goto(f"{bench.panel.url}/?fixedDpr=0.5")
                page.get_by_role("button", name="Halt", exact=True).wait_for(timeout=CONNECT_TIMEOUT_S * 1000)
                bench.wait(lambda: bench.panel.client_count >= 1, "the browser's connection")
                page.wait_for_timeout(SETTLE_MS)

            def disconnect():
                page.goto("about:blank")
                bench.wait(lambda: bench.panel.client_count == 0, "the browser's disconnection")

            connect()
            bench.episode(settings, "warm-up")
            received = {"with": 0, "without": 0}
            for i, phase in enumerate(("without", "with", "with", "without") * args.rounds):
                switched = (phase == "with") != bool(bench.panel.client_count)
                if switched:
                    (connect if phase == "with" else disconnect)()
                before = frames[0]
                run = bench.episode(settings, phase)
                run["fresh"] = switched  # the first run since the page (dis)connected
                page.wait_for_timeout(300)  # Playwright delivers the frames' events while it waits
                run["frames"] = frames[0] - before
                received[phase] += run["frames"]
                bench.runs.append(run)
                print(f"run {i + 1}: {phase:7s} {len(run['actions'])} steps, median period "
                      f"{np.median(run['period_s']) * 1e3:.1f} ms, {run['frames']} websocket frames", flush=True)
        finally:
            ctx.close()
            bench.panel.stop()
    return {"runs": bench.runs, "received": received}, {"chromium": chromium_version()}


def chromium_version() -> str:
    try:
        return subprocess.run([CHROMIUM, "--version"], check=False, capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "chromium (version unknown)"


def summarise(runs: list[dict]) -> dict:
    """Per-step medians over each phase's runs and the step-by-step ratios: all runs, and the
    settled ones only (each phase's second run after the switch, against the same of the
    other phase); within a phase, the first run after the switch against the second."""
    actions = [r["actions"] for r in runs]
    if any(a != actions[0] for a in actions):
        raise RuntimeError("bench/panel.py: the episodes differ (actions): nothing to pair step by step")
    by = {ph: [r for r in runs if r["phase"] == ph] for ph in ("without", "with")}

    def per_step(rows, key):
        return np.median([r[key] for r in rows], axis=0)

    def ratio(a, b, key):
        return float(np.nanmedian(per_step(a, key) / per_step(b, key))) if a and b else float("nan")

    fresh = {ph: [r for r in rows if r["fresh"]] for ph, rows in by.items()}
    settled = {ph: [r for r in rows if not r["fresh"]] for ph, rows in by.items()}
    out = {"steps": len(actions[0]), "runs": {ph: len(rows) for ph, rows in by.items()}}
    for key in ("period_s", "cpu_s", "step_ms"):
        out[key] = {ph: float(np.nanmedian(per_step(rows, key))) for ph, rows in by.items()}
        out[key] |= {"ratio": ratio(by["with"], by["without"], key),
                     "settled": ratio(settled["with"], settled["without"], key),
                     "switch": {ph: ratio(fresh[ph], settled[ph], key) for ph in by}}
    out["p90_period_s"] = {ph: float(np.percentile(np.concatenate([r["period_s"] for r in rows]), 90))
                           for ph, rows in by.items()}
    out["episode_s"] = {ph: float(np.median([r["episode_s"] for r in rows])) for ph, rows in by.items()}
    out["per_run_period_ms"] = {ph: [float(np.median(r["period_s"]) * 1e3) for r in rows] for ph, rows in by.items()}
    return out


def report(args, s: dict, received: dict, meta: dict, started, loads, elapsed_s: float) -> str:
    cmd = " ".join(["bench/panel.py", *args.argv])
    ms = 1e3
    rows = [("wall-clock decision period (ms)", "period_s", ms, ".1f"),
            ("loop thread's CPU per step (ms)", "cpu_s", ms, ".2f"),
            ("the step's own time, `timings_ms.step` (ms)", "step_ms", 1.0, ".1f")]
    lines = ["# Panel benchmark (`bench/panel.py`): the loop with a browser page connected and without", "",
             (f"`{cmd}`, {started:%Y-%m-%d %H:%M} UTC; {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores, load average {loads[0][0]:.1f} / {loads[0][1]:.1f} / {loads[0][2]:.1f} "
             f"(1 / 5 / 15 min) at the start, {loads[1][0]:.1f} / {loads[1][1]:.1f} / {loads[1][2]:.1f} at the end "
             f"(a shared machine: compare the columns of one run, not runs); Python {platform.python_version()}, "
             f"viser {version('viser')}, MuJoCo {version('mujoco')}, {meta['chromium']}; {elapsed_s:.0f} s in all."), "",
             (f"The shipped sim cell (`{os.path.relpath(args.config, REPO)}`, K = {args.k}, SMD gate off), "
             f"`{TASK}` / {CONDITION}, seed {args.seed}, {s['steps']} steps per episode, identical in every run "
             f"(checked); {s['runs']['without']} runs without and {s['runs']['with']} with the page, ABBA order, "
             f"after one unmeasured run with the page. The page received {received['with']} websocket frames "
             f"during the runs with it ({received['without']} without: on `about:blank`)."), "",
             "## Medians per step (over the runs of a phase, then over the steps)", "",
             ("| | without a page | with a page | with / without | the same, settled runs | switch: without "
             "| switch: with |"),
             "|---|---:|---:|---:|---:|---:|---:|"]
    for label, key, scale, fmt in rows:
        v = s[key]
        lines.append(f"| {label} | {v['without'] * scale:{fmt}} | {v['with'] * scale:{fmt}} | {v['ratio']:.3f} "
                     f"| {v['settled']:.3f} | {v['switch']['without']:.3f} | {v['switch']['with']:.3f} |")
    lines += [(f"| wall-clock period, 90th percentile over all steps (ms) | {s['p90_period_s']['without'] * ms:.1f} "
              f"| {s['p90_period_s']['with'] * ms:.1f} | | | | |"),
              (f"| episode, first to last step (s) | {s['episode_s']['without']:.2f} | {s['episode_s']['with']:.2f} "
              f"| {s['episode_s']['with'] / s['episode_s']['without']:.3f} | | | |"), "",
              "Median wall-clock period of each run (ms, in the order run): without "
              + ", ".join(f"{v:.1f}" for v in s["per_run_period_ms"]["without"]) + "; with "
              + ", ".join(f"{v:.1f}" for v in s["per_run_period_ms"]["with"]) + ".", "",
              ("Ratios are medians of the step-by-step ratios. In the ABBA order each phase's runs come in "
              "pairs: the first right after the page connected (or went to `about:blank`), the second after it; "
              "\"settled\" compares the second runs of both phases, \"switch\" a phase's first runs with its "
              "second (without a page, the spread with nothing changed; with a page, whether its first seconds "
              "cost more: it loads the robot's meshes and compiles its shaders, and each run starts "
              f"{SETTLE_MS / 1000:.0f} s after the connect). The loop thread's CPU per step is the work the loop "
              "does; the wall-clock period adds the time it waits for a core. The decision period on the twin's "
              "own clock "
              "is 0.1 s by construction and says nothing about the panel; the wall-clock period is the time the "
              "loop needs per step, which on a real arm has to fit in that 0.1 s."), "",
              ("On this machine chromium renders its software WebGL on the same cores as the loop and the twin's "
              "camera rendering, so a connected page competes with the loop for CPU; the loop's own process does "
              "the same work either way (docs/operator-guide.md, \"Timing\"). On a robot PC with the browser on "
              "another machine that contention is not there. These figures are not asserted by any test."), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="ABBA rounds (each: 2 runs without, 2 with)")
    p.add_argument("--steps", type=int, default=40, help="decisions per episode")
    p.add_argument("--seed", type=int, default=3, help="the episode's seed (the same in every run)")
    p.add_argument("--k", type=int, default=10, help="candidates per decision")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="loop configuration (the twin)")
    p.add_argument("--write", nargs="?", type=Path, const=DOC, default=None, metavar="PATH",
                   help=f"also write the markdown (default path {os.path.relpath(DOC, REPO)})")
    args = p.parse_args(argv)
    args.argv = list(argv if argv is not None else sys.argv[1:])
    if args.rounds < 1 or args.steps < 3:
        p.error("--rounds must be >= 1 and --steps >= 3")
    args.config = args.config.resolve()
    started = datetime.datetime.now(datetime.UTC)
    loads, t0 = [os.getloadavg()], time.perf_counter()
    measured, meta = measure(args)
    loads.append(os.getloadavg())
    text = report(args, summarise(measured["runs"]), measured["received"], meta, started, loads,
                  time.perf_counter() - t0)
    print(text)
    if args.write is not None:
        out = write_text_atomic(args.write if args.write.is_absolute() else Path.cwd() / args.write, text)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
