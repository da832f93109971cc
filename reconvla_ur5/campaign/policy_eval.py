"""``reconvla-ur5 evaluate-policy``: closed-loop success of policy checkpoints on the twin.

::

    reconvla-ur5 evaluate-policy --checkpoint out/train/step-04000 out/train/step-08000 \\
        --episodes 30 --seed 1000 --workers 2 --out out/eval --keep-best checkpoints/sim

Each checkpoint runs ``--episodes`` episodes of every task (seeds ``S .. S+N-1``, the same
scenes for every checkpoint) through the control loop with the sim cell's configuration, in
``--mode`` (default: ``default``, the first of K candidates) with the SMD gate off, so the
figure is the policy's own. Seeds the checkpoint's demonstrations used are refused: the
evaluation is on held-out scenes only. Per checkpoint: success per task with Wilson 95 %
intervals, how the other episodes ended (protective stop by cause, max steps, safety holds),
written to ``OUT/<checkpoint name>/closed_loop.json`` with every episode's record under
``OUT/<checkpoint name>/episodes/``; a checkpoint whose weights were already evaluated there
with the same settings is not run again (its stored result is used). ``--keep-best DEST`` copies the checkpoint with the most
successes (ties: the later one given) to ``DEST`` and adds its ``closed_loop`` section to
``DEST/eval.json``, so the shipped checkpoint is chosen by success, not by loss.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from reconvla_ur5.campaign.workers import init_worker_process

RESULT_FILE = "closed_loop.json"
STOP_CAUSES = (("contact force", "contact force"), ("joint position limit", "joint limit"),
               ("safety boundary", "safety boundary"), ("singularity", "singularity"),
               ("self-collision", "self-collision"))


def end_class(row: dict) -> str:
    """How an episode ended, in the categories of ``closed_loop.json``."""
    reason = row.get("end_reason") or ""
    stop = next((f"protective stop: {label}" for key, label in STOP_CAUSES if key in reason), "protective stop: other")
    if row.get("success"):  # a protective stop fails a trial (docs/conventions.md, "Success")
        return "success"
    if row.get("protective_stop"):
        return stop
    if reason.startswith("max_steps"):
        return "max steps, held by safety" if row.get("holds") else "max steps"
    return reason.split(":")[0] or "other"


def eval_config(config_path: Path, checkpoint: Path, mode: str, k: int | None, actions_per_decision: int | None):
    """The sim cell's configuration for one checkpoint: gate off, and the calibration only
    where the mode needs it (``cqr``), since another policy's CQR model would mean nothing."""
    from reconvla_ur5.control.config import load_config

    cfg = load_config(config_path).replace("policy", checkpoint=Path(checkpoint).resolve())
    rel = {"mode": mode, "smd_gate": False, "smd": None}
    if mode != "cqr":
        rel["cqr"] = None
    if k is not None:
        rel["k"] = k
    cfg = cfg.replace("reliability", **rel)
    # The twin runs on its simulated clock: a slow decision on a loaded machine changes nothing
    # but the wall-clock watchdog, so its limit is wide and each episode a function of its seed.
    loop = {"decision_timeout_s": 120.0}
    if actions_per_decision is not None:
        loop["actions_per_decision"] = actions_per_decision
    return cfg.replace("loop", **loop)


def demo_seeds(checkpoint: Path) -> dict[str, set[int]]:
    """The scene seeds per task of the checkpoint's demonstrations (``training.demo_seeds``)."""
    data = json.loads((Path(checkpoint) / "config.json").read_text())
    seeds = data.get("training", {}).get("demo_seeds", {})
    return {task: set(v) for task, v in seeds.items()}


_POLICIES: dict = {}


def run_job(job: dict) -> dict:
    """One episode of one checkpoint; returns its result row."""
    from reconvla_ur5.control.build import load_policy, load_reliability
    from reconvla_ur5.control.episode import run_twin_episode
    from reconvla_ur5.envs.task_env import TaskEnv
    from reconvla_ur5.envs.tasks import load_task

    cfg = eval_config(Path(job["config"]), Path(job["checkpoint"]), job["mode"], job["k"],
                      job["actions_per_decision"])
    key = str(cfg.policy.checkpoint)
    if key not in _POLICIES:
        _POLICIES.clear()
        _POLICIES[key] = load_policy(cfg)
    cqr, smd, threshold = load_reliability(cfg)
    task = load_task(job["task"])
    env = TaskEnv(cfg)
    t0 = time.monotonic()
    try:
        result = run_twin_episode(cfg, env, (_POLICIES[key], cqr, smd, threshold), task, "standard", job["seed"],
                                  Path(job["folder"]), max_steps=job["max_steps"])
    finally:
        env.close()
    row = result.to_json()
    row.update(checkpoint=job["name"], wall_s=round(time.monotonic() - t0, 2))
    return row


def summarise(rows: list[dict], tasks: list[str]) -> dict:
    """Success per task and overall (Wilson 95 %), end classes, steps."""
    from reconvla_ur5.reliability.metrics import wilson_interval

    def block(mine: list[dict]) -> dict:
        n, ok = len(mine), sum(bool(r["success"]) for r in mine)
        ends: dict[str, int] = {}
        for r in mine:
            ends[end_class(r)] = ends.get(end_class(r), 0) + 1
        lo, hi = wilson_interval(ok, n) if n else (None, None)
        return {"episodes": n, "successes": ok, "rate": ok / n if n else None, "wilson95": [lo, hi],
                "ends": dict(sorted(ends.items()))}

    per_task = {t: block([r for r in rows if r["task"] == t]) for t in tasks}
    return {"tasks": per_task, "all": block(rows)}


def evaluate(checkpoints: list[Path], tasks: list[str], episodes: int, seed: int, out: Path, *,
             config: Path, mode: str = "default", k: int | None = None, actions_per_decision: int | None = None,
             max_steps: int | None = None, workers: int = 1, progress: bool = True) -> dict[str, dict]:
    """Evaluate every checkpoint; returns ``{checkpoint name: closed_loop summary}``."""
    from reconvla_ur5.files import sha256_file, write_json_atomic

    names = [Path(c).resolve().name for c in checkpoints]
    if len(set(names)) != len(names):
        raise ValueError(f"--checkpoint: folder names must differ (they name the results), got {names}")
    seeds = list(range(seed, seed + episodes))
    settings = {"mode": mode, "k": k, "actions_per_decision": actions_per_decision, "max_steps": max_steps,
                "condition": "standard", "smd_gate": False, "seeds": [seed, seed + episodes - 1],
                "task_names": list(tasks)}
    results: dict[str, dict] = {}
    digests = {name: sha256_file(Path(ckpt) / "model.safetensors") for ckpt, name in zip(checkpoints, names, strict=True)}
    jobs = []
    for ckpt, name in zip(checkpoints, names, strict=True):
        done = out / name / RESULT_FILE
        if done.is_file():  # the same evaluation of the same weights ran before: reuse it
            old = json.loads(done.read_text())
            if old.get("weights_sha256") == digests[name] and all(old.get(key) == v for key, v in settings.items()):
                results[name] = {**old, **summarise(old["episodes"], tasks)}
                continue
        used = demo_seeds(ckpt)
        for task in tasks:
            clash = sorted(used.get(task, set()) & set(seeds))
            if clash:
                raise ValueError(f"--seed: seeds {clash[:5]}{'...' if len(clash) > 5 else ''} of {task} are scenes "
                                 f"of {ckpt}'s demonstrations; evaluate on held-out seeds")
        eval_config(config, ckpt, mode, k, actions_per_decision)  # a bad checkpoint or value fails here, once
        for task in tasks:
            for s in seeds:
                jobs.append({"config": str(config), "checkpoint": str(ckpt), "name": name, "mode": mode, "k": k,
                             "actions_per_decision": actions_per_decision, "max_steps": max_steps,
                             "task": task, "seed": s,
                             "folder": str(out / name / "episodes" / f"{task}-s{s}")})
    rows: list[dict] = []
    bar = None
    pending = [c for c, n in zip(checkpoints, names, strict=True) if n not in results]
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="evaluate-policy", unit="episode", file=sys.stderr)
    t0 = time.monotonic()
    try:
        if workers == 1:
            init_worker_process()
            for job in jobs:
                rows.append(run_job(job))
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=init_worker_process) as pool:
                for fut in as_completed([pool.submit(run_job, job) for job in jobs]):
                    rows.append(fut.result())
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    for ckpt in pending:
        name = Path(ckpt).resolve().name
        mine = sorted((r for r in rows if r["checkpoint"] == name), key=lambda r: (tasks.index(r["task"]), r["seed"]))
        summary = {"checkpoint": name, "weights_sha256": digests[name], **settings,
                   **summarise(mine, tasks),
                   "episodes": [{key: r[key] for key in ("task", "seed", "success", "steps", "end_reason",
                                                          "protective_stop", "holds", "wall_s")} for r in mine],
                   "wall_s": round(time.monotonic() - t0, 1), "workers": workers}
        write_json_atomic(out / name / RESULT_FILE, summary)
        results[name] = summary
    return {n: results[n] for n in names}


def keep_best(checkpoints: list[Path], results: dict[str, dict], dest: Path) -> Path:
    """Copy the checkpoint with the most successes (ties: the later one) to ``dest``; its
    closed-loop summary goes into ``dest/eval.json`` as ``closed_loop``."""
    from reconvla_ur5.files import atomic_folder, write_json_atomic

    best = max(reversed(checkpoints), key=lambda c: results[Path(c).resolve().name]["all"]["successes"])
    src = Path(best).resolve()
    dest = Path(dest)
    if src != dest.resolve():
        with atomic_folder(dest) as tmp:
            shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("resume*", "step-*"),  # not the run's other states
                            dirs_exist_ok=True)
    eval_path = dest / "eval.json"
    data = json.loads(eval_path.read_text()) if eval_path.is_file() else {}
    data["closed_loop"] = results[src.name]
    write_json_atomic(eval_path, data)
    return src


def describe(results: dict[str, dict]) -> str:
    lines = []
    for name, r in results.items():
        a = r["all"]
        lines.append(f"{name}: {a['successes']}/{a['episodes']} = {a['rate']:.2f} "
                     f"[{a['wilson95'][0]:.2f}, {a['wilson95'][1]:.2f}]  ends {a['ends']}")
        for task, t in r["tasks"].items():
            lines.append(f"  {task}: {t['successes']}/{t['episodes']}  {t['ends']}")
    return "\n".join(lines)
