"""Campaign throughput: the local process pool against Ray actors and Ray tasks, one reduced spec.

The same reduced campaign (default: ``campaigns/action_selection.toml``'s four diagonal cells —
each task once, each selection mode once — × 4 trials, ``max_steps`` 30, the shipped sim cell
``configs/sim.toml`` / ``checkpoints/sim``, K = 10, two 128² cameras) run four ways in one
process, one after the other, each into its own fresh campaign folder:

- ``local, --workers 1``: ``run_campaign(backend="local", workers=1)`` (trials in this process);
- ``local, --workers 2``: the spawn ``ProcessPoolExecutor`` (``runner._init_worker`` once per process);
- ``ray actors, 2``: ``run_campaign(backend="ray", workers=2)`` (``campaign/ray_backend.py``:
  a local Ray instance with 2 CPUs, two warm ``TrialRunner`` actors);
- ``ray tasks, 2``: written here — one ``ray.remote`` task per trial, each calling
  ``runner._init_worker`` (the policy loaded by every task) and then ``runner.run_trial``; the
  driver commits each row with ``CampaignStore.commit`` as ``run_campaign`` does.

Measured per run: wall time, trials per minute end to end and in steady state (between the
w-th and the last row's commit, w = workers), start-up until the first trial starts (ray.init,
actor or pool start, policy loads, the driver's ``check_artifacts``), process CPU time per trial
of the processes that ran trials (``/proc/PID/stat`` sampled every 0.2 s from the moment each
process's first in-progress marker appears; the render threads — Mesa llvmpipe — counted
apart), the warm RSS / PSS / anonymous RSS of those processes (``/proc/PID/status``,
``smaps_rollup``; psutil is not needed), and CPU and RSS of everything else the run started
(Ray's GCS, raylet, agents, idle workers; the pool's resource tracker). Besides: Ray's fixed
start-up cost on its own (``import ray``, ``ray.init``, two empty actors, two ``TrialRunner``
actors, ``ray.shutdown``), a one-decision trial (the per-trial fixed cost), the driver's commit
time and the bytes a trial writes. From these it works out on paper what a 64-core node and a
cluster of such nodes would reach, and how long the five full-size campaigns (trials × cells
of ``campaigns/*.toml``) would take.

    .venv/bin/python bench/campaign.py                                  # print the figures
    .venv/bin/python bench/campaign.py --write docs/bench-campaign.md   # and write the page
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import platform
import resource
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from reconvla_ur5.campaign import runner  # noqa: E402
from reconvla_ur5.campaign.spec import CampaignSpec, load_spec  # noqa: E402
from reconvla_ur5.campaign.store import CampaignStore  # noqa: E402
from reconvla_ur5.files import write_text_atomic  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024
SAMPLE_S = 0.2
NODE_CORES = 64
NODES = (1, 4, 16)
MiB = 1024.0


# ---------------------------------------------------------------------- /proc sampling
def proc_cpu(pid: int, tid: int | None = None) -> float | None:
    """utime + stime of a process (or one of its threads), seconds."""
    path = f"/proc/{pid}/task/{tid}/stat" if tid else f"/proc/{pid}/stat"
    try:
        with open(path) as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / TICK


def proc_status(pid: int) -> dict[str, int]:
    """VmRSS, RssAnon, VmHWM (kB) and Threads of a process."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "RssAnon", "VmHWM", "Threads"):
                    out[key] = int(value.split()[0])
    except OSError:
        pass
    return out


def proc_pss(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def proc_cmd(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def render_threads(pid: int) -> tuple[int, float]:
    """Mesa llvmpipe's render threads of a process: how many, their CPU seconds."""
    n, cpu = 0, 0.0
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return 0, 0.0
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as fh:
                comm = fh.read().strip()
        except OSError:
            continue
        if comm.startswith("llvmpipe"):
            n += 1
            cpu += proc_cpu(pid, int(tid)) or 0.0
    return n, cpu


def descendants(root: int) -> set[int]:
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    parent[int(name)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, todo = set(), [root]
    while todo:
        p = todo.pop()
        for child, ppid in parent.items():
            if ppid == p and child not in out:
                out.add(child)
                todo.append(child)
    return out


class Sampler(threading.Thread):
    """Every ``SAMPLE_S``: the processes this one started and this one itself (CPU, RSS), and
    the campaign's in-progress markers (``running/*.json`` name the pid running each trial:
    the first marker of a pid fixes its CPU before its first trial)."""

    def __init__(self, running: Path):
        super().__init__(daemon=True)
        self.running, self.stop_event = running, threading.Event()
        self.me = os.getpid()
        self.procs: dict[int, dict] = {}
        self.first_trial_cpu: dict[int, float] = {}
        self.marker_cpu: dict[int, list[float]] = {}  # pid → its CPU when each of its trials started
        self.seen_markers: set[str] = set()
        self.rss_ticks: list[dict[int, int]] = []
        self.ticks = 0

    def run(self) -> None:
        while not self.stop_event.is_set():
            self.tick()
            self.stop_event.wait(SAMPLE_S)
        self.tick()

    def tick(self) -> None:
        self.ticks += 1
        if self.running.is_dir():
            for marker in self.running.glob("*.json"):
                if marker.name in self.seen_markers:
                    continue
                try:
                    import json

                    pid = int(json.loads(marker.read_text())["pid"])
                except (OSError, ValueError, KeyError):
                    continue  # being written: next tick
                self.seen_markers.add(marker.name)
                cpu = proc_cpu(pid)
                if cpu is not None:
                    self.first_trial_cpu.setdefault(pid, cpu)
                    self.marker_cpu.setdefault(pid, []).append(cpu)
        rss_now = {}
        for pid in descendants(self.me) | {self.me} | set(self.first_trial_cpu):
            cpu = proc_cpu(pid)
            if cpu is None:
                continue
            st = proc_status(pid)
            p = self.procs.setdefault(pid, {"cmd": proc_cmd(pid), "cpu0": cpu, "rss_max": 0, "rss": 0, "anon": 0,
                                            "hwm": 0, "threads": 0})
            p["cpu"] = cpu
            if "VmRSS" not in st:  # exiting (a zombie has no memory left): keep its last figures
                continue
            p["rss"] = st.get("VmRSS", 0)
            p["anon"] = st.get("RssAnon", 0)
            p["hwm"] = st.get("VmHWM", 0)
            p["threads"] = st.get("Threads", 0)
            p["rss_max"] = max(p["rss_max"], p["rss"])
            if pid in self.first_trial_cpu:
                p["render_threads"], p["render_cpu"] = render_threads(pid)
                if self.ticks % 5 == 1 or "pss" not in p:
                    p["pss"] = proc_pss(pid) or p.get("pss", 0)
            if pid != self.me:
                rss_now[pid] = p["rss"]
        self.rss_ticks.append(rss_now)

    def other_rss_peak_kb(self, workers) -> int:
        """Peak over the ticks of the summed RSS of the processes that never ran a trial."""
        return max((sum(v for p, v in tick.items() if p not in workers) for tick in self.rss_ticks), default=0)

    def finish(self) -> None:
        self.stop_event.set()
        self.join()


# ---------------------------------------------------------------------- the reduced spec
def reduced_spec(path: Path, cells: int, trials: int, max_steps: int) -> CampaignSpec:
    spec = load_spec(path).with_trials(trials)
    all_cells = spec.cells
    if cells >= len(all_cells):
        picked = all_cells
    else:  # spread over the grid: for action_selection's 4 × 4, the diagonal (each task, each mode)
        picked = tuple(all_cells[round(i * (len(all_cells) - 1) / max(1, cells - 1))] for i in range(cells))
    return dataclasses.replace(spec, cells=picked, max_steps=max_steps)


# ---------------------------------------------------------------------- the four ways
def run_local(spec: CampaignSpec, out: Path, workers: int) -> dict:
    runner.run_campaign(spec, out, workers=workers, progress=False, log=lambda *_: None)
    return {}


def run_ray_actors(spec: CampaignSpec, out: Path, workers: int) -> dict:
    runner.run_campaign(spec, out, workers=workers, progress=False, log=lambda *_: None, backend="ray")
    return {}


def run_ray_tasks(spec: CampaignSpec, out: Path, workers: int) -> dict:
    """One Ray task per trial, each loading the policy itself; the driver commits."""
    import ray

    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        @ray.remote(num_cpus=1, max_retries=3)
        def one_trial(spec_json: dict, job: dict):
            import os
            import resource
            import time

            from reconvla_ur5.campaign import runner as r

            def cpu():
                u = resource.getrusage(resource.RUSAGE_SELF)
                return u.ru_utime + u.ru_stime

            c0, t0 = cpu(), time.monotonic()
            r._init_worker(spec_json)  # the policy, loaded by this task
            c1, t1 = cpu(), time.monotonic()
            row, staged = r.run_trial(job)
            c2, t2 = cpu(), time.monotonic()
            with open("/proc/self/status") as fh:
                rss = next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))
            return row, staged, {"pid": os.getpid(), "init_cpu_s": c1 - c0, "init_wall_s": t1 - t0,
                                 "trial_cpu_s": c2 - c1, "trial_wall_s": t2 - t1, "rss_kb": rss}

        store = CampaignStore(out)
        provenance = runner.check_artifacts(spec)  # what run_campaign checks before anything runs
        store.write_campaign({"name": spec.name, "experiment": spec.experiment, "spec": spec.to_json(),
                              "config": str(spec.config), "provenance": provenance, "k": provenance["k"],
                              "smd_threshold": provenance["smd_threshold"],
                              "runs": [{"workers": workers, "backend": "ray tasks (bench/campaign.py)"}]})
        jobs, _ = runner.plan(spec, store, False)
        spec_ref = ray.put(spec.to_json())
        pending = [one_trial.remote(spec_ref, job) for job in jobs]
        infos, commit_s = [], []
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            row, staged, info = ray.get(ready[0])
            t = time.monotonic()
            store.commit(row["cell"], row["trial"], Path(staged), row)
            commit_s.append(time.monotonic() - t)
            infos.append(info)
        store.clear_staging()
        store.write_summary(store.read_campaign())
        return {"tasks": infos, "commit_s": commit_s}
    finally:
        ray.shutdown()


def measure(name: str, fn, spec: CampaignSpec, out: Path, workers: int) -> dict:
    """Run one way under the sampler; the figures of that run."""
    print(f"{name} ...", flush=True)
    load0 = os.getloadavg()
    sampler = Sampler(out / "running")
    sampler.start()
    t_wall0, t0 = time.time(), time.monotonic()
    extra = fn(spec, out, workers)
    wall = time.monotonic() - t0
    sampler.finish()
    load1 = os.getloadavg()
    store = CampaignStore(out)
    rows = store.rows()
    n = len(rows)
    commits = sorted(store.row_path(r["cell"], r["trial"]).stat().st_mtime - t_wall0 for r in rows)
    starts = sorted(store.row_path(r["cell"], r["trial"]).stat().st_mtime - t_wall0 - r["wall_s"] for r in rows)
    w = min(workers, n)
    steady = (n - w) / (commits[-1] - commits[w - 1]) * 60 if n > w and commits[-1] > commits[w - 1] else None
    pids = sorted(sampler.first_trial_cpu)
    procs = sampler.procs
    trial_cpu = sum(procs[p]["cpu"] - sampler.first_trial_cpu[p] for p in pids if p in procs)
    # steady: from each worker's second trial on (its first one also pays the lazy imports of
    # the environment and the loop: mujoco, pinocchio, the episode code)
    later = [p for p in pids if p in procs and len(sampler.marker_cpu[p]) > 1]
    steady_cpu = (sum(procs[p]["cpu"] - sampler.marker_cpu[p][1] for p in later)
                  / sum(len(sampler.marker_cpu[p]) - 1 for p in later)) if later else None
    first_cpu = statistics.mean(sampler.marker_cpu[p][1] - sampler.marker_cpu[p][0] for p in later) if later else None
    render_cpu = sum(procs[p].get("render_cpu", 0.0) for p in pids if p in procs)
    others = {p: v for p, v in procs.items() if p not in pids and p != sampler.me}
    res = {
        "name": name, "workers": workers, "trials": n, "wall_s": wall, "load0": load0, "load1": load1,
        "per_min": n / wall * 60, "steady_per_min": steady, "first_start_s": starts[0],
        "trial_wall_s": statistics.mean(r["wall_s"] for r in rows),
        "steps": statistics.mean(r["steps"] for r in rows), "steps_all": [r["steps"] for r in rows],
        "end_reasons": sorted({r["end_reason"].split(" (")[0] for r in rows}),
        "successes": sum(bool(r["success"]) for r in rows),
        "worker_pids": pids, "cpu_all_trials_s": trial_cpu / n,
        "cpu_per_trial_s": steady_cpu if steady_cpu is not None else trial_cpu / n, "first_trial_cpu_s": first_cpu,
        # a worker process's CPU before its first trial: start, imports, policy load (and, for an
        # actor, its provenance checks); not for --workers 1 (this process)
        "setup_cpu_s": statistics.mean(sampler.first_trial_cpu[p] for p in pids if p != sampler.me)
        if any(p != sampler.me for p in pids) else None,
        "render_share": render_cpu / trial_cpu if trial_cpu else None,
        "render_threads": max((procs[p].get("render_threads", 0) for p in pids if p in procs), default=0),
        "threads": max((procs[p].get("threads", 0) for p in pids if p in procs), default=0),
        "rss_mib": statistics.mean(procs[p]["rss"] / MiB for p in pids if p in procs),
        "pss_mib": statistics.mean(procs[p].get("pss", 0) / MiB for p in pids if p in procs),
        "anon_mib": statistics.mean(procs[p]["anon"] / MiB for p in pids if p in procs),
        "hwm_mib": max(procs[p]["hwm"] / MiB for p in pids if p in procs),
        "other_cpu_s": sum(v["cpu"] - v["cpu0"] for v in others.values()),
        "other_rss_mib": sampler.other_rss_peak_kb(set(pids)) / MiB,
        "other_cmds": sorted({v["cmd"].split()[0].rsplit("/", 1)[-1] for v in others.values() if v["cmd"]}),
        "bytes_per_trial": sum(f.stat().st_size for f in (out / "episodes").rglob("*") if f.is_file()) / n,
        "seeds": sorted((r["cell"], r["trial"], r["seed"]) for r in rows),
        "outcomes": sorted((r["cell"], r["trial"], r["steps"], bool(r["success"])) for r in rows),
    }
    if "tasks" in extra:
        t = extra["tasks"]
        res["task_processes"] = len({x["pid"] for x in t})
        firsts, seen = set(), set()
        for i, x in enumerate(t):  # in commit order; a process's first task also pays the imports
            if x["pid"] not in seen:
                seen.add(x["pid"])
                firsts.add(i)
        rest = [x for i, x in enumerate(t) if i not in firsts] or t
        res["task_init_cpu_s"] = statistics.mean(x["init_cpu_s"] for x in rest)
        res["task_init_wall_s"] = statistics.mean(x["init_wall_s"] for x in rest)
        res["task_trial_cpu_s"] = statistics.mean(x["trial_cpu_s"] for x in rest)
        res["cpu_per_trial_s"] = statistics.mean(x["init_cpu_s"] + x["trial_cpu_s"] for x in rest)
        res["cpu_all_trials_s"] = statistics.mean(x["init_cpu_s"] + x["trial_cpu_s"] for x in t)
        res["commit_ms"] = statistics.median(extra["commit_s"]) * 1e3
        res["commit_ms_max"] = max(extra["commit_s"]) * 1e3
    print(f"  {n} trials in {wall:.1f} s: {res['per_min']:.2f} /min end to end, "
          f"{steady or float('nan'):.2f} /min steady; CPU/trial {res['cpu_per_trial_s']:.2f} s, "
          f"RSS/worker {res['rss_mib']:.0f} MiB", flush=True)
    return res


def ray_startup(spec: CampaignSpec, workers: int, root: Path) -> dict:
    """Ray's fixed cost, step by step, on a local instance with ``workers`` CPUs."""
    print("ray start-up ...", flush=True)
    out = {}
    t = time.monotonic()
    import ray

    from reconvla_ur5.campaign import ray_backend

    out["import_s"] = time.monotonic() - t
    t = time.monotonic()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    out["init_s"] = time.monotonic() - t
    try:
        @ray.remote(num_cpus=1)
        class Empty:
            def pid(self) -> int:
                return os.getpid()

        t = time.monotonic()
        empties = [Empty.remote() for _ in range(workers)]
        epids = ray.get([e.pid.remote() for e in empties])
        out["empty_actors_s"] = time.monotonic() - t
        out["empty_rss_mib"] = statistics.mean(proc_status(p).get("VmRSS", 0) / MiB for p in epids)
        for e in empties:
            ray.kill(e)
        t = time.monotonic()
        provenance = runner.check_artifacts(spec)
        out["driver_check_s"] = time.monotonic() - t
        t = time.monotonic()
        files = ray_backend.content_hashes(spec)  # the checkout's files, hashed on the driver too
        out["driver_check_s"] += time.monotonic() - t
        cls = ray_backend._trial_runner_class()
        t = time.monotonic()
        actors = [cls.remote(spec, provenance, files, str(root)) for _ in range(workers)]
        apids = ray.get([a.check.remote() for a in actors])  # check-and-load; the actor's process id
        out["trial_actors_s"] = time.monotonic() - t
        out["fresh_actor_rss_mib"] = statistics.mean(proc_status(p).get("VmRSS", 0) / MiB for p in apids)
        out["fresh_actor_hwm_mib"] = statistics.mean(proc_status(p).get("VmHWM", 0) / MiB for p in apids)
        daemons = descendants(os.getpid()) - set(apids)
        out["daemon_rss_mib"] = sum(proc_status(p).get("VmRSS", 0) for p in daemons) / MiB
        out["daemons"] = len(daemons)
        for a in actors:
            ray.kill(a)
    finally:
        t = time.monotonic()
        ray.shutdown()
        out["shutdown_s"] = time.monotonic() - t
    out["total_s"] = out["init_s"] + out["trial_actors_s"] + out["driver_check_s"] + out["shutdown_s"]
    return out


def one_decision_trial(spec: CampaignSpec, root: Path, repeats: int = 2) -> float:
    """CPU of a trial with one decision, in this process (its ``_WORKER`` is warm from the
    ``--workers 1`` run): environment build, reset, one decision, the episode's files."""
    probe = dataclasses.replace(spec, max_steps=1, trials=repeats)
    store = CampaignStore(root)
    root.mkdir(parents=True)
    jobs, _ = runner.plan(probe, store, False)
    cpus = []
    for job in jobs[:repeats]:
        u0 = resource.getrusage(resource.RUSAGE_SELF)
        runner.run_trial(job)
        u1 = resource.getrusage(resource.RUSAGE_SELF)
        cpus.append(u1.ru_utime + u1.ru_stime - u0.ru_utime - u0.ru_stime)
    return statistics.mean(cpus)


# ---------------------------------------------------------------------- the page
def paper_campaigns() -> list[dict]:
    from reconvla_ur5.envs.tasks import load_task

    out = []
    for path in sorted((REPO / "campaigns").glob("*.toml")):
        spec = load_spec(path)
        steps = statistics.mean(spec.max_steps or load_task(c.task).max_steps for c in spec.cells)
        out.append({"name": spec.name, "file": path.name, "cells": len(spec.cells), "trials": spec.trials,
                    "total": len(spec.cells) * spec.trials, "max_steps": steps})
    return out


def hm(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def fmt(x, spec=".2f", none="–"):
    return none if x is None else format(x, spec)


def report(args, spec: CampaignSpec, runs: list[dict], start: dict, probe_cpu: float, started_at: str,
           load0, load1, total_s: float) -> list[str]:
    import ray
    import torch

    by = {r["name"]: r for r in runs}
    l1, l2, ra, rt = (by[k] for k in ("local, --workers 1", "local, --workers 2", "ray actors", "ray tasks"))
    same_trials = all(r["seeds"] == l1["seeds"] for r in runs)
    same_outcomes = all(r["outcomes"] == l1["outcomes"] for r in runs)
    cells = ", ".join(f"`{c.id}`" for c in spec.cells)
    lines = [
        "# Campaign throughput: local process pool, Ray actors, Ray tasks", "",
        f"`bench/campaign.py --cells {args.cells} --trials-per-cell {args.trials_per_cell} --max-steps "
        f"{args.max_steps} --workers {args.workers}`, {started_at}; {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, torch {torch.__version__}, Ray {ray.__version__}, "
        f"`MUJOCO_GL={os.environ.get('MUJOCO_GL')}` (Mesa llvmpipe on the CPU); load average "
        f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} (1 / 5 / 15 min) at the start, {load1[0]:.1f} / "
        f"{load1[1]:.1f} / {load1[2]:.1f} at the end (other jobs share the machine; absolute times vary 3–6× "
        f"between days, the side-by-side ratios much less); {total_s / 60:.1f} min in all.", "",
        f"The spec: `{Path(spec.source).relative_to(REPO)}` reduced to {len(spec.cells)} cells ({cells}) × "
        f"{spec.trials} trials = {len(spec.cells) * spec.trials} trials, `max_steps = {spec.max_steps}` (the full "
        f"spec: the task's 150), K = {spec.k}, the shipped sim cell (`configs/sim.toml`, `checkpoints/sim`, "
        f"`calibration/sim`), two 128² cameras rendered every decision. The four runs one after the other in "
        f"one process, each into a fresh campaign folder; every run ran the same {len(l1['seeds'])} trials with the "
        f"same seeds ({'yes' if same_trials else 'NO'}) and got the same outcomes and step counts "
        f"({'yes' if same_outcomes else 'NO'}): {l1['successes']} successes, {l1['steps']:.1f} steps per trial on "
        f"average ({min(l1['steps_all'])}–{max(l1['steps_all'])}), ends: {', '.join(l1['end_reasons'])}.", "",
        "*end to end*: trials / wall time of the whole run (start-up, every trial, shut-down); *steady*: trials "
        "committed between the w-th and the last commit / that time (w = workers); *start-up*: from the call to "
        "the first trial's start (row file's mtime − its `wall_s`); *trial wall*: rows' mean `wall_s`; *CPU / "
        "trial*: CPU time (user + system, every thread) of the processes that ran trials, from each one's second "
        "trial on, / those trials (Ray tasks: each task's own `getrusage`, its policy load included, a process's "
        "first task left out); *1st trial*: a worker's first trial, which also pays the lazy imports of the "
        "environment and the loop (mujoco, pinocchio, the episode code); *worker set-up*: a worker process's CPU "
        "before its first trial (interpreter, imports, policy load; an actor's provenance checks); *render*: the "
        "share of the trials' CPU in Mesa's llvmpipe threads; memory: the trial processes' RSS / PSS / anonymous "
        "RSS after their last trial (the warm worker); *other*: CPU and peak RSS of every other process the run "
        "started.", "",
        "| backend | workers | trials | wall s | trials/min end to end | trials/min steady | start-up s | trial wall s "
        "| CPU / trial s | 1st trial CPU s | worker set-up CPU s | render | RSS / worker MiB | PSS | anon "
        "| other: CPU s / RSS MiB |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['name']} | {r['workers']} | {r['trials']} | {r['wall_s']:.1f} | **{r['per_min']:.2f}** | "
            f"{fmt(r['steady_per_min'])} | {r['first_start_s']:.1f} | {r['trial_wall_s']:.2f} | "
            f"**{r['cpu_per_trial_s']:.2f}** | {fmt(r['first_trial_cpu_s'])} | {fmt(r['setup_cpu_s'])} | "
            f"{fmt(r['render_share'], '.0%')} | {r['rss_mib']:.0f} | "
            f"{r['pss_mib']:.0f} | {r['anon_mib']:.0f} | {r['other_cpu_s']:.1f} / {r['other_rss_mib']:.0f} "
            f"({', '.join(r['other_cmds'][:6]) or 'none'}) |")

    def ratio(a, b, key):
        return fmt(a[key] / b[key] if a[key] and b[key] else None)

    lines += [
        "", "Side by side (same run, same trials):", "",
        "| ratio | end to end | steady | CPU / trial |", "|---|---:|---:|---:|",
        f"| local 2 workers / local 1 worker | {ratio(l2, l1, 'per_min')} | {ratio(l2, l1, 'steady_per_min')} | "
        f"{ratio(l2, l1, 'cpu_per_trial_s')} |",
        f"| Ray actors / local 2 workers | {ratio(ra, l2, 'per_min')} | {ratio(ra, l2, 'steady_per_min')} | "
        f"{ratio(ra, l2, 'cpu_per_trial_s')} |",
        f"| Ray tasks / Ray actors | {ratio(rt, ra, 'per_min')} | {ratio(rt, ra, 'steady_per_min')} | "
        f"{ratio(rt, ra, 'cpu_per_trial_s')} |", "",
        f"Ray tasks: {rt['task_processes']} worker processes ran the {rt['trials']} tasks (Ray reuses a task "
        f"worker, so imports are paid once per process, the policy load once per task); loading the policy "
        f"(`runner._init_worker`) took {rt['task_init_cpu_s']:.2f} s CPU / {rt['task_init_wall_s']:.2f} s wall per "
        f"task, the trial itself {rt['task_trial_cpu_s']:.2f} s CPU. The driver's `CampaignStore.commit` (move the "
        f"episode, write the row with fsync, drop the marker) took {rt['commit_ms']:.1f} ms median, "
        f"{rt['commit_ms_max']:.1f} ms max on this machine's local disk; a trial writes "
        f"{l1['bytes_per_trial'] / 1e3:.0f} kB (`steps.jsonl`, `episode.json`, `scores.json`, the row). Trial "
        f"processes had up to {max(r['threads'] for r in runs)} threads, {max(r['render_threads'] for r in runs)} "
        f"of them llvmpipe's (it starts one per CPU the machine reports, up to its maximum).", "",
        "## Ray's fixed start-up cost", "",
        f"A local Ray instance with {args.workers} CPUs, measured on its own before the Ray runs:", "",
        "| step | s |", "|---|---:|",
        f"| `import ray` (+ `campaign.ray_backend`) in the driver | {start['import_s']:.2f} |",
        f"| `ray.init(num_cpus={args.workers})` (GCS, raylet, agents) | {start['init_s']:.2f} |",
        f"| {args.workers} empty actors up (`pid()` answered) | {start['empty_actors_s']:.2f} |",
        f"| the driver's `runner.check_artifacts(spec)` (run_campaign, every backend) + `ray_backend.content_hashes` | "
        f"{start['driver_check_s']:.2f} |",
        f"| {args.workers} `TrialRunner` actors up: process, imports, their own `check_artifacts` + "
        f"`content_hashes` checks, `_init_worker` (the policy) | {start['trial_actors_s']:.2f} |",
        f"| `ray.shutdown()` | {start['shutdown_s']:.2f} |",
        f"| **fixed cost** (init + driver check + actors + shutdown) | **{start['total_s']:.2f}** |", "",
        f"Memory: an empty actor {start['empty_rss_mib']:.0f} MiB RSS, a fresh `TrialRunner` (policy loaded, no "
        f"trial yet) {start['fresh_actor_rss_mib']:.0f} MiB (peak {start['fresh_actor_hwm_mib']:.0f} MiB), Ray's "
        f"{start['daemons']} other processes {start['daemon_rss_mib']:.0f} MiB together.", "",
    ]
    lines += scaling(args, spec, runs, ra, l2, start, probe_cpu)
    lines += meaning(runs, l1, l2, ra, rt, start)
    lines += [
        "## Not measured here", "",
        "One 2-core machine: no multi-node Ray cluster, no NFS, no KubeRay. The cluster figures above are "
        "arithmetic from this machine's per-trial CPU and memory; on a real cluster measure the first minutes of a "
        "campaign (`campaign.json`'s `runs[]` and the rows' `wall_s`, `worker.node`) before trusting them. The "
        "driver's commit time was measured on local disk; on NFS each commit's two fsyncs and the rename travel to "
        "the server, so time `reconvla-ur5 campaign` on the shared volume itself at the node count you plan.", "",
    ]
    return lines


def scaling(args, spec, runs, ra, l2, start, probe_cpu) -> list[str]:
    """Per-trial CPU and memory → a 64-core node, N nodes, the five paper campaigns."""
    steps = ra["steps"]
    c = ra["cpu_per_trial_s"]
    per_step = max((c - probe_cpu) / (steps - 1), 0.0) if steps > 1 else c
    fixed = max(probe_cpu - per_step, 0.0)
    paper = paper_campaigns()
    total = sum(p["total"] for p in paper)
    full_cpu = {p["name"]: fixed + per_step * p["max_steps"] for p in paper}
    cores = args.node_cores
    rss = ra["rss_mib"]
    pss = ra["pss_mib"]
    commit_ms = next(r for r in runs if r["name"] == "ray tasks")["commit_ms"]
    full_mean = sum(full_cpu[p["name"]] * p["total"] for p in paper) / total
    lines = [
        "## Scaling on paper", "",
        f"From the Ray-actor run: **{c:.2f} s CPU per trial** at {steps:.1f} decisions; a one-decision trial in "
        f"this process costs {probe_cpu:.2f} s, so a trial is ≈ {fixed:.2f} s fixed (environment build and reset, "
        f"files) + **{per_step * 1e3:.0f} ms CPU per decision** (K = {spec.k} candidates, CQR, SMD, safety, physics, "
        f"two renders). A full-size trial runs until success, a protective stop or the task's limit (150 "
        f"decisions): the figures below assume **every trial runs to the limit** — {fixed + per_step * 150:.1f} s "
        f"CPU — an upper bound (in the 2026-12-16 full-size runs, `docs/results.md`, half of the selection trials "
        f"ended in a protective stop within 15–25 steps). Memory per worker: {rss:.0f} MiB RSS warm "
        f"({pss:.0f} MiB PSS: shared library pages counted once per node, not per worker).", "",
        "Assumptions: trials are CPU-bound and use one core each (one torch thread; the render threads add to "
        "the same CPU time and are counted in it); Ray gives one CPU per actor (`num_cpus=1`), so a node runs "
        "as many actors as it has cores and each core is busy all the time; the trial's CPU time on a free core "
        "is its wall time; shared storage throughput is not limiting (each trial writes "
        f"{ra['bytes_per_trial'] / 1e3:.0f} kB; the driver commits rows one at a time); no stragglers — a "
        "campaign's wall time is its fixed start-up plus ⌈trials / actors⌉ rounds of one trial.", "",
        f"| | actors | trials/min (150-step trials) | memory for the actors (RSS / PSS) | commits / s at the driver |",
        "|---|---:|---:|---:|---:|",
        f"| this machine, measured (steady, {ra['workers']} actors, {steps:.0f}-step trials) | {ra['workers']} | "
        f"{fmt(ra['steady_per_min'])} ({steps:.0f}-step) | {ra['workers'] * ra['rss_mib'] / MiB:.1f} / "
        f"{ra['workers'] * pss / MiB:.1f} GiB | {fmt((ra['steady_per_min'] or 0) / 60)} |",
    ]
    for n in args.nodes:
        actors = cores * n
        rate = actors * 60 / full_mean
        lines.append(f"| {n} × {cores}-core node{'s' if n > 1 else ''} | {actors} | {rate:,.0f} | "
                     f"{actors * rss / MiB:,.0f} / {actors * pss / MiB:,.0f} GiB | {rate / 60:.1f} |")
    lines += [
        "", f"The driver commits every row itself: {commit_ms:.1f} ms per commit here, i.e. at most "
        f"{1e3 / commit_ms:,.0f} commits / s on local disk. Where the table's commit rate nears that (on NFS, "
        "where the fsyncs cost a round trip to the server each, sooner), the driver, not the CPUs, sets the pace.",
        "", f"The five full-size campaigns (`campaigns/*.toml`, trials × cells; {total:,} trials), at "
        f"{fixed + per_step * 150:.1f} s CPU per 150-step trial, with Ray's measured fixed cost "
        f"({start['total_s']:.0f} s here; assumed the same on a cluster, where the actors start in parallel — a "
        "thousand actors hashing and loading the artifacts from one NFS server at once may take longer) added once "
        "per campaign:", "",
        "| campaign | cells × trials | trials | this machine, 2 workers | 1 node (64 actors) | "
        + " | ".join(f"{n} nodes ({cores * n} actors)" for n in args.nodes if n > 1) + " |",
        "|---|---|---:|---:|---:|" + "---:|" * sum(n > 1 for n in args.nodes),
    ]
    sums = [0.0] * (1 + len(args.nodes))
    for p in paper:
        t_trial = full_cpu[p["name"]]
        cols = []
        for i, actors in enumerate([ra["workers"]] + [cores * n for n in args.nodes]):
            t = start["total_s"] + math.ceil(p["total"] / actors) * t_trial
            sums[i] += t
            cols.append(hm(t))
        lines.append(f"| `{p['file']}` | {p['cells']} × {p['trials']} | {p['total']} | " + " | ".join(cols) + " |")
    lines.append(f"| **all five** | | **{total:,}** | " + " | ".join(f"**{hm(s)}**" for s in sums) + " |")
    busy = l2["trial_wall_s"] / l2["cpu_per_trial_s"] if l2["cpu_per_trial_s"] else float("nan")
    lines += [
        "", f"For comparison, the 2026-12-16 full-size runs on this machine with `--workers 2` (previous policy, many "
        "early protective stops, tests running beside them) took about 130 min for the 1,040 trials "
        f"(`docs/results.md`), against {hm(sums[0])} for 150-step trials above: the bound assumes cores the "
        "campaign has to itself, and that run shared its 2 cores with test runs (in this run, on a quieter "
        f"machine, a trial's wall time was {busy:.1f}× its CPU time with 2 workers). At 16 nodes "
        "every campaign is a single round: "
        "its time is Ray's start-up plus its longest trial, and more nodes buy nothing; below one round per "
        "campaign, running the five campaigns at once (five drivers, or one after the other on a cluster that "
        "autoscales down) is what uses the cores.", "",
    ]
    return lines


def meaning(runs, l1, l2, ra, rt, start) -> list[str]:
    lines = ["## What the figures mean", ""]
    if l1["steady_per_min"] and l2["steady_per_min"]:
        lines.append(
            f"- **Two local workers give {l2['steady_per_min'] / l1['steady_per_min']:.2f}× one** in steady state "
            f"(ideal 2× on 2 free cores; this machine's cores are shared with other jobs, load "
            f"{l2['load0'][0]:.1f} at that run's start). CPU per trial is "
            f"{l2['cpu_per_trial_s'] / l1['cpu_per_trial_s']:.2f}× the one-worker figure: what a trial costs does "
            "not depend on how many run beside it, so the per-trial CPU is the figure to scale by.")
    if ra["steady_per_min"] and l2["steady_per_min"]:
        lines.append(
            f"- **Ray actors run trials at {ra['steady_per_min'] / l2['steady_per_min']:.2f}× the local pool's "
            f"steady rate** with the same 2 workers and {ra['cpu_per_trial_s'] / l2['cpu_per_trial_s']:.2f}× its CPU "
            f"per trial: a warm actor is a warm pool process. What Ray adds is fixed: "
            f"{ra['first_start_s']:.1f} s to the first trial against the pool's {l2['first_start_s']:.1f} s, and "
            f"its daemons ({ra['other_cpu_s']:.1f} s CPU over the run, {ra['other_rss_mib']:.0f} MiB) — on 2 "
            f"cores that is a visible share of a {ra['wall_s']:.0f} s run, on a campaign of hours nothing.")
    if rt["steady_per_min"] and ra["steady_per_min"]:
        rate, cpu = rt["steady_per_min"] / ra["steady_per_min"], rt["cpu_per_trial_s"] / ra["cpu_per_trial_s"]
        lo, hi = min(r["cpu_per_trial_s"] for r in runs), max(r["cpu_per_trial_s"] for r in runs)
        weights = sum(f.stat().st_size for f in (REPO / "checkpoints" / "sim").glob("*.safetensors")) / 1e6
        setup = rt["setup_cpu_s"] or 0.0
        lines.append(
            f"- **Actors or tasks**: Ray reuses a task's worker process ({rt['task_processes']} processes ran the "
            f"{rt['trials']} tasks), so a task per trial pays only the policy load again — "
            f"{rt['task_init_cpu_s']:.2f} s CPU per task for the compact policy ({weights:.1f} MB of weights), "
            f"{rt['task_init_cpu_s'] / rt['task_trial_cpu_s']:.0%} of a {rt['steps']:.0f}-step trial. Tasks ran at "
            f"{rate:.2f}× the actors' steady rate and {cpu:.2f}× their CPU per trial"
            + (f" — the same within this machine's noise: the same {rt['trials']} trials cost {lo:.2f}–{hi:.2f} s "
               "CPU each across the four runs." if lo <= rt["cpu_per_trial_s"] and abs(cpu - 1) <= (hi - lo) / lo
               else ".")
            + f" Without that reuse (a fresh process per task, `max_calls=1`) a task would pay the worker set-up "
            f"column, {setup:.1f} s CPU (interpreter, imports, policy) = {setup / rt['task_trial_cpu_s']:.1f}× a "
            f"{rt['steps']:.0f}-step trial; and the load grows with the policy: one that takes L s to load adds L to "
            "every trial as tasks, once per worker as actors (π0's weights are GBs). Actors are the right shape: what "
            "is expensive to build (policy, scorers, the provenance check) is built once per worker, and each "
            "worker's trial loop is the local pool's.")
    lines.append(
        f"- **Memory is not the limit**: a warm worker holds {ra['rss_mib']:.0f} MiB RSS ({ra['pss_mib']:.0f} MiB "
        f"PSS, {ra['anon_mib']:.0f} MiB anonymous), so 64 of them fit in "
        f"{64 * ra['rss_mib'] / MiB:.0f} GiB; a 64-core node with 4 GiB per core has room to spare. π0 workers would "
        "change this (each actor holds its own copy of the weights).")
    lines.append("")
    return lines


# ---------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", type=Path, default=REPO / "campaigns" / "action_selection.toml")
    p.add_argument("--cells", type=int, default=4, help="cells of the spec, spread over its grid")
    p.add_argument("--trials-per-cell", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=30, help="decisions per trial at most")
    p.add_argument("--workers", type=int, default=2, help="the parallel runs' workers / actors / task slots")
    p.add_argument("--node-cores", type=int, default=NODE_CORES, help="cores of a node, for the paper scaling")
    p.add_argument("--nodes", type=int, nargs="+", default=list(NODES), help="cluster sizes for the paper scaling")
    p.add_argument("--keep", action="store_true", help="keep the campaign folders (printed)")
    p.add_argument("--write", type=Path, default=None, metavar="PATH", help="also write the markdown there")
    args = p.parse_args(argv)
    if args.cells < 1 or args.trials_per_cell < 1 or args.max_steps < 2 or args.workers < 2:
        p.error("--cells, --trials-per-cell >= 1, --max-steps >= 2, --workers >= 2")
    spec = reduced_spec(args.spec, args.cells, args.trials_per_cell, args.max_steps)
    started_at = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    started, load0 = time.monotonic(), os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    try:
        runs = [measure("local, --workers 1", lambda s, o, w: run_local(s, o, 1), spec, tmp / "local-1", 1)]
        probe = one_decision_trial(spec, tmp / "probe")
        print(f"one-decision trial: {probe:.2f} s CPU", flush=True)
        runs.append(measure("local, --workers 2", run_local, spec, tmp / "local-2", args.workers))
        start = ray_startup(spec, args.workers, tmp / "startup")
        print(f"  ray fixed cost {start['total_s']:.1f} s", flush=True)
        runs.append(measure("ray actors", run_ray_actors, spec, tmp / "ray-actors", args.workers))
        runs.append(measure("ray tasks", run_ray_tasks, spec, tmp / "ray-tasks", args.workers))
        load1 = os.getloadavg()
        lines = report(args, spec, runs, start, probe, started_at, load0, load1, time.monotonic() - started)
    finally:
        if args.keep:
            print(f"campaign folders kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    text = "\n".join(lines)
    print(text)
    if args.write is not None:
        out = write_text_atomic(args.write if args.write.is_absolute() else Path.cwd() / args.write, text)
        print(f"wrote {out}")
    same = all(r["outcomes"] == runs[0]["outcomes"] for r in runs)
    if not same:
        print("the four runs' trials differ in outcome or steps (the twin is deterministic: a bug)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
