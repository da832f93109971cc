"""``reconvla-ur5 campaign``: every trial of a spec on the twin, crash-safe and resumable.

::

    reconvla-ur5 campaign --spec campaigns/action_selection.toml --out out/selection --workers 2
    reconvla-ur5 campaign --spec campaigns/action_selection.toml --out out/selection --resume
    reconvla-ur5 campaign --spec campaigns/workspace_edge.toml --out out/edge-small --trials-per-cell 5

Each trial is one episode through the control loop (``reconvla_ur5.control``) with the seed
:func:`reconvla_ur5.campaign.spec.trial_seed` gives it, stored as an episode folder plus a
results row (``reconvla_ur5.campaign.store``). A campaign killed at any moment and restarted
with ``--resume`` runs exactly the trials without a row, interrupted ones again from their
seed. ``--workers N`` runs trials in N processes (one torch thread each).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import uuid
from pathlib import Path

from reconvla_ur5.campaign.spec import CampaignSpec, Cell, trial_seed
from reconvla_ur5.campaign.store import CampaignStore, trial_name
from reconvla_ur5.campaign.workers import init_worker_process
from reconvla_ur5.conventions import ACTION_DIM
from reconvla_ur5.files import REPO_ROOT, sha256_file

SCORES_JSON = "scores.json"


# ----------------------------------------------------------------------- configuration
def base_config(spec_json: dict):
    """The spec's loop configuration with its ``[overrides]`` applied (a bad key is a
    ``ValueError`` naming the spec and the section)."""
    from reconvla_ur5.control.config import _SECTIONS, load_config, toml_values

    cfg = load_config(spec_json["config"])
    for section, values in spec_json.get("overrides", {}).items():
        source = spec_json["source"]
        # Checked as the same table in a configuration file would be (types, finite numbers).
        values = toml_values(_SECTIONS[section], values, source, section, Path(source).parent, f"overrides.{section}")
        try:
            cfg = cfg.replace(section, **values)
        except ValueError as err:
            raise ValueError(f"{spec_json['source']}: [overrides.{section}]: {err}") from None
    return cfg


def cell_config(base, cell: Cell, k: int | None):
    """The loop configuration of one cell: the base configuration with the cell's values."""
    rel = {key: v for key, v in (("mode", cell.mode), ("k", k), ("smd_gate", cell.smd_gate)) if v is not None}
    cfg = base.replace("reliability", **rel) if rel else base
    return cfg.replace("safety", mode=cell.safety) if cell.safety else cfg


def _artifact_sha256(folder: Path | None, stem: str) -> str | None:
    """One digest over ``stem.json`` and ``stem.safetensors`` (the threshold and the offset
    live in the JSON, the weights and statistics in the safetensors)."""
    if folder is None or not (folder / f"{stem}.safetensors").is_file():
        return None
    return hashlib.sha256("".join(str(sha256_file(folder / f"{stem}{ext}")) for ext in (".json", ".safetensors"))
                          .encode()).hexdigest()


def check_same_artifacts(stored: dict, now: dict, root: Path) -> None:
    """A resumed campaign must run on the artifacts and inputs it started with: trials of one
    campaign never mix policies, calibrations, loop configurations, tasks or scene files."""
    for key in ("policy", "cqr", "smd", "scorers"):
        if stored.get(key) != now.get(key):
            raise ValueError(f"{root / 'campaign.json'}: the {key} artifacts changed since this campaign started "
                             f"({stored.get(key)} → {now.get(key)}); its trials would mix them: start a new --out")
    changed = sorted(f for f in set(stored.get("files", {})) | set(now.get("files", {}))
                     if stored.get("files", {}).get(f) != now.get("files", {}).get(f))
    if "files" in stored and changed:
        raise ValueError(f"{root / 'campaign.json'}: {', '.join(changed)} changed since this campaign started; its "
                         f"trials would mix them: restore the file(s) or start a new --out")


def input_files(spec: CampaignSpec, base) -> dict[str, str | None]:
    """sha256 of every file a trial reads besides the calibration artifacts (hashed apart):
    the loop configuration, every file of the policy checkpoint, the task files of the grid,
    the conditions, workspace and object catalogue, keyed by :func:`checkout_name`."""
    from reconvla_ur5.envs.conditions import CONDITIONS_PATH
    from reconvla_ur5.envs.objects import CATALOGUE_PATH
    from reconvla_ur5.envs.tasks import TASKS_DIR, WORKSPACE_PATH

    paths = [Path(spec.config), CONDITIONS_PATH, WORKSPACE_PATH, CATALOGUE_PATH]
    paths += [TASKS_DIR / f"{t}.toml" for t in sorted({c.task for c in spec.cells})]
    ckpt = base.policy.checkpoint
    if ckpt is not None and Path(ckpt).is_dir():
        paths += sorted(f for f in Path(ckpt).iterdir() if f.is_file() and f.suffix in (".json", ".safetensors"))
    return {checkout_name(f): sha256_file(f) for f in paths}


def checkout_name(path: Path) -> str:
    """A file's name as every node of a campaign writes it: relative to the checkout when inside
    it (nodes may hold the checkout at different paths), else absolute."""
    f = Path(path).resolve()
    return str(f.relative_to(REPO_ROOT)) if f.is_relative_to(REPO_ROOT) else str(f)


def code_version() -> str | None:
    """The checkout's commit (``+dirty`` with uncommitted changes to tracked files), or
    ``None`` outside a git checkout — recorded per run, printed by the report."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def check_artifacts(spec: CampaignSpec) -> dict:
    """Load everything every cell needs and check the widths agree; returns the provenance
    (paths, sha256, threshold) for ``campaign.json``. Raises ``ValueError`` naming the file."""
    from reconvla_ur5.control.build import check_parts, load_policy, load_reliability
    from reconvla_ur5.reliability.cqr import CQR

    base = base_config(spec.to_json())
    policy = load_policy(base)
    latent = int(policy.latent_dim)
    threshold, cqr_model = None, None
    for cell in spec.cells:
        cfg = cell_config(base, cell, spec.k)
        cqr, smd, threshold_c = load_reliability(cfg)
        threshold = threshold if threshold_c is None else threshold_c
        cqr_model = cqr_model or cqr
        check_parts(cfg, policy, cqr, smd)
    for name, folder in spec.scorers.items():
        for f in ("cqr.json", "cqr.safetensors"):
            if not (folder / f).is_file():
                raise ValueError(f"{spec.source}: [scorers] {name}: {folder / f} missing; produce it with "
                                 f"`reconvla-ur5 calibrate cqr --variant ... --out {folder}`")
        model = CQR.load(folder)
        if model.feature_width != latent + ACTION_DIM:
            raise ValueError(f"{folder / 'cqr.json'}: feature width {model.feature_width} does not match the "
                             f"policy's latent width {latent} + {ACTION_DIM} = {latent + ACTION_DIM} ([scorers] {name})")
    ckpt = base.policy.checkpoint
    weights = sorted(ckpt.glob("*.safetensors")) if ckpt and ckpt.is_dir() else []
    r = base.reliability
    return {"policy": {"kind": base.policy.kind, "checkpoint": str(ckpt),
                       "sha256": {w.name: sha256_file(w) for w in weights}},
            "cqr": {"folder": str(r.cqr), "sha256": _artifact_sha256(r.cqr, "cqr"),
                    "nominal_coverage": None if cqr_model is None else 1.0 - float(cqr_model.alpha)},
            "smd": {"folder": str(r.smd), "sha256": _artifact_sha256(r.smd, "smd")},
            "scorers": {n: {"folder": str(f), "sha256": _artifact_sha256(f, "cqr")}
                        for n, f in spec.scorers.items()},
            "files": input_files(spec, base), "smd_threshold": threshold, "latent_dim": latent,
            "k": spec.k if spec.k is not None else base.reliability.k}


# ------------------------------------------------------------------------ the worker side
class _Worker:
    """What a worker process keeps between trials: the base configuration, the policy, the
    extra CQR scorers (loaded once)."""

    def __init__(self, spec_json: dict):
        from reconvla_ur5.control.build import load_policy
        from reconvla_ur5.reliability.cqr import CQR

        self.spec_json = spec_json
        self.base = base_config(spec_json)
        self.policy = load_policy(self.base)
        self.scorers = {n: CQR.load(f) for n, f in spec_json["scorers"].items()}


class _RecordingPolicy:
    """The policy, keeping the last decision's candidates so extra scorers can read the
    executed candidate's latent (the loop publishes actions, not latents)."""

    def __init__(self, policy):
        self._policy, self.last = policy, None

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def sample(self, observation, k, generator):
        self.last = self._policy.sample(observation, k, generator)
        return self.last

    def reset(self):
        self.last = None
        self._policy.reset()


class ExpertLabels:
    """Closed-loop coverage labels: a decision observer that runs the scripted expert beside
    the policy (privileged state, the same way ``calibration.closed_loop`` labels D_τ) and,
    at every decision with an executed candidate and a CQR bound, records the candidate's
    true error (the CQR model's own target, e.g. DIS) and whether the bound covers it.

    The expert is stateful (its phases follow the scene), so it is asked at every decision,
    scored or not. Tasks the expert cannot demonstrate get no labels."""

    def __init__(self, env, task, cqr):
        from reconvla_ur5.envs.expert import ScriptedExpert

        self.env, self.cqr = env, cqr
        usable = task.demonstrate and cqr is not None and cqr.variant != "piw"
        self.expert = ScriptedExpert(task) if usable else None
        self.started = False
        self.bounds: list[float] = []
        self.errors: list[float] = []
        self.problem: str | None = None if usable else ("task not demonstrable" if not task.demonstrate
                                                        else "no scalar CQR bound")

    def __call__(self, view) -> None:
        from reconvla_ur5.conventions import action_from_target

        if self.expert is None:
            return
        state = self.env.privileged_state()
        try:
            if not self.started:
                self.expert.reset(state)
                self.started = True
            target, grip = self.expert.act(state)
        except (ValueError, ArithmeticError, KeyError) as err:  # labels stop; the trial goes on
            self.expert, self.problem = None, f"expert failed: {type(err).__name__}: {err}"
            return
        if view.index is None or view.bounds is None:
            return  # mean mode executes no candidate; a hold scores nothing
        a_gt = action_from_target(view.tcp_pose_base, target, grip)
        a_hat = view.actions[view.index, 0]
        self.errors.append(float(self.cqr.target(a_hat[None], a_gt[None])[0]))
        self.bounds.append(float(view.bounds[view.index]))

    def summary(self) -> dict:
        """Per-episode sums (what the clustered coverage interval needs) and the problem, if any."""
        b, e = self.bounds, self.errors
        return {"decisions": len(b), "covered": int(sum(x <= y for x, y in zip(e, b))),
                "bound_sum": float(sum(b)), "error_sum": float(sum(e)), "problem": self.problem}


_WORKER: _Worker | None = None


def _init_worker(spec_json: dict) -> None:
    """Pool initialiser: the worker process set-up, then load the policy once."""
    global _WORKER
    init_worker_process()
    _WORKER = _Worker(spec_json)


def _episode_scores(folder: Path, result_scores: dict, variant_steps: dict[str, list[float]],
                    baseline_dims: str = "pose") -> dict:
    """Per-episode scores ``{name: {max, mean, final}}``: the loop's (``smd``, ``cqr_chosen``,
    ``cqr_min``), the action-instability baselines over the executed actions (``A-PI``,
    ``A-VI``, ``A-AI``, window 8; over the 6 pose components unless ``baseline_dims`` is
    ``"all"``: the 0 / 1 grip command would swamp the pose deltas, and DIS leaves it out too)
    and each extra CQR scorer on the executed candidate."""
    import numpy as np

    from reconvla_ur5.control.records import aggregate
    from reconvla_ur5.conventions import POSE_DIMS
    from reconvla_ur5.reliability.baselines import (
        MIN_ACTIONS,
        action_instability_series,
    )

    scores = dict(result_scores)
    actions = []
    with open(folder / "steps.jsonl") as fh:
        for line in fh:
            rec = json.loads(line)
            if rec.get("action") is not None and rec.get("command") is not None:
                actions.append(rec["action"])
    if len(actions) >= MIN_ACTIONS:
        series = action_instability_series(np.asarray(actions, dtype=float), window=8,
                                           dims=None if baseline_dims == "all" else slice(0, POSE_DIMS))
        for j, name in enumerate(("A-PI", "A-VI", "A-AI")):
            scores[name] = aggregate(series[:, j].tolist())
    else:
        scores.update({n: aggregate([]) for n in ("A-PI", "A-VI", "A-AI")})
    for name, values in variant_steps.items():
        scores[name] = aggregate(values)
    return scores


def run_trial(job: dict, operator=None) -> tuple[dict, str]:
    """One trial into ``staging/``; returns ``(row, staged folder)`` for the caller to commit.

    Writes the in-progress marker first, so a trial that dies leaves it behind."""
    from reconvla_ur5.control.build import load_reliability
    from reconvla_ur5.control.episode import run_twin_episode
    from reconvla_ur5.control.operator import OperatorChannel, TrialPlace
    from reconvla_ur5.control.records import EVENT_SMD_HALT
    from reconvla_ur5.envs.task_env import TaskEnv
    from reconvla_ur5.envs.tasks import load_task
    from reconvla_ur5.files import write_json_atomic
    from reconvla_ur5.reliability.cqr import features

    w = _WORKER
    store = CampaignStore(job["root"])
    cell = Cell(**job["cell"])
    name = trial_name(cell.id, job["index"])
    store.mark_running(name, {"cell": cell.id, "index": job["index"], "seed": job["seed"], "attempt": job["attempt"],
                              "pid": os.getpid(), "started_at": time.time()})
    t0 = time.monotonic()
    cfg = cell_config(w.base, cell, job["k"])
    cqr, smd, threshold = load_reliability(cfg)
    task = load_task(cell.task)
    staged = store.staging / f"{name}.{job['token']}"
    operator = operator or OperatorChannel()
    policy = _RecordingPolicy(w.policy)
    variant_steps = {n: [] for n in w.scorers}

    def score_variants(view) -> None:
        if policy.last is None or view.index is None:
            for values in variant_steps.values():
                values.append(float("nan"))
            return
        x = features(policy.last.latents[view.index:view.index + 1, 0], policy.last.actions[view.index:view.index + 1, 0])
        for n, model in w.scorers.items():
            variant_steps[n].append(float(model.score(x, nonfinite="nan")[0]))

    env = TaskEnv(cfg)
    labels = ExpertLabels(env, task, cqr)
    try:
        result = run_twin_episode(cfg, env, (policy, cqr, smd, threshold), task, cell.condition, job["seed"],
                                  staged, max_steps=job["max_steps"], operator=operator,
                                  trial=TrialPlace(index=job["index"], total=job["trials"], name=name),
                                  decision_observers=(labels,) + ((score_variants,) if w.scorers else ()))
    finally:
        env.close()
    if operator.interrupted is not None:
        # A signal reached the loop through its channel (campaign --panel): the episode ended
        # safely but is no result. Its marker stays, so --resume runs it again.
        from reconvla_ur5.control.loop import Interrupted

        raise Interrupted(operator.interrupted)
    halt_zone = None
    zones: dict[str, int] = {}
    with open(staged / "steps.jsonl") as fh:
        for line in fh:
            rec = json.loads(line)
            if rec.get("zone"):
                zones[rec["zone"]] = zones.get(rec["zone"], 0) + 1
            if rec.get("event") == EVENT_SMD_HALT and halt_zone is None:
                halt_zone = rec.get("zone") or "unknown"
    scores = _episode_scores(staged, result.scores, variant_steps, w.spec_json.get("baseline_dims", "pose"))
    write_json_atomic(staged / SCORES_JSON, {"aggregated": scores, "per_decision": variant_steps,
                                             "coverage": {"bound": labels.bounds, "error": labels.errors}})
    row = result.to_json()
    row.update(scores=scores, campaign=job["campaign"], cell=cell.id, cell_axes=cell.as_dict(), trial=job["index"],
               attempt=job["attempt"], k=cfg.reliability.k, smd_threshold=threshold, halt_zone=halt_zone,
               coverage=labels.summary(),
               zone_steps=zones, wall_s=time.monotonic() - t0, max_steps=job["max_steps"] or task.max_steps)
    return row, str(staged)


def _pool_trial(job: dict) -> tuple[dict, str]:
    return run_trial(job)


# ------------------------------------------------------------------------ the main side
def plan(spec: CampaignSpec, store: CampaignStore, resume: bool) -> tuple[list[dict], list[str]]:
    """The jobs still to run, and the names of interrupted trials that will re-run. With
    ``resume``, an interrupted trial's partial folders are removed first."""
    markers = store.markers() if resume else {}
    jobs, interrupted = [], []
    token = uuid.uuid4().hex[:8]
    for cell in spec.cells:
        for i in range(spec.trials):
            if store.done(cell.id, i) and not (resume and store.orphaned(cell.id, i)):
                continue
            name = trial_name(cell.id, i)
            attempt = 1
            if name in markers or store.done(cell.id, i):  # interrupted, or its episode folder was deleted
                interrupted.append(name)
                attempt = int(markers.get(name, {}).get("attempt", 1)) + 1
            store.discard_partial(cell.id, i)
            jobs.append({"root": str(store.root), "token": token, "campaign": spec.name, "cell": cell.as_dict(),
                         "index": i, "seed": trial_seed(spec.seed, cell, i), "attempt": attempt,
                         "k": spec.k, "max_steps": spec.max_steps, "trials": spec.trials})
    return jobs, interrupted


def _check_resumable(spec: CampaignSpec, meta: dict, root: Path) -> None:
    """The stored campaign must be the same grid, seed and trial settings (the trial count may
    change: seeds do not depend on it)."""
    stored, now = meta.get("spec", {}), spec.to_json()
    same = [c["id"] for c in stored.get("cells", [])] == [c.id for c in spec.cells] and all(
        stored.get(k, d) == now[k] for k, d in (("seed", None), ("k", None), ("max_steps", None), ("overrides", None),
                                                 ("scorers", None), ("config", None), ("baseline_dims", "all")))
    if not same:
        raise ValueError(f"{root / 'campaign.json'}: holds campaign {meta.get('name')!r} with other cells, "
                         f"seed or settings than {spec.source}; resume it with its own spec or choose another --out")


class _Progress:
    """Two tqdm bars: cells complete and trials complete."""

    def __init__(self, spec: CampaignSpec, store: CampaignStore, enabled: bool):
        self.spec, self.cells, self.trials, self.postfix = spec, None, None, {}
        if not enabled:
            return
        from tqdm import tqdm

        done = {c.id: sum(store.done(c.id, i) for i in range(spec.trials)) for c in spec.cells}
        self.per_cell, self.successes = done, 0
        self.cells = tqdm(total=len(spec.cells), initial=sum(d == spec.trials for d in done.values()),
                          desc="cells", unit="cell", position=0, file=sys.stderr)
        self.trials = tqdm(total=len(spec.cells) * spec.trials, initial=sum(done.values()), desc="trials",
                           unit="trial", position=1, file=sys.stderr)

    def running(self, done: int, running: int) -> None:
        """A backend's count of trials in flight, shown beside the last one."""
        if self.trials is not None:
            self.postfix["running"] = running
            self.trials.set_postfix(self.postfix, refresh=False)

    def update(self, row: dict) -> None:
        if self.trials is None:
            return
        self.per_cell[row["cell"]] += 1
        if self.per_cell[row["cell"]] == self.spec.trials:
            self.cells.update(1)
        self.successes += bool(row.get("success"))
        self.postfix.update(last=f"{row['cell']}#{row['trial']}", ok_this_run=self.successes)
        self.trials.set_postfix(self.postfix, refresh=False)
        self.trials.update(1)

    def close(self) -> None:
        for bar in (self.trials, self.cells):
            if bar is not None:
                bar.close()


BACKENDS = ("local", "ray")


def run_campaign(spec: CampaignSpec, out: Path, *, resume: bool = False, workers: int | None = 1,
                 progress: bool = True, operator_factory=None, log=print, backend: str = "local",
                 address: str | None = None) -> list[dict]:
    """Run every trial of ``spec`` without a row under ``out``; returns all rows.

    ``backend`` ``local``: ``workers`` processes of this machine; ``ray``: actors on the Ray
    cluster at ``address`` (``None``: a local one), ``workers`` of them (``None``: one per
    cluster CPU; ``campaign.ray_backend``). ``operator_factory(job) -> OperatorChannel``
    (optional, local with ``workers == 1`` only) gives each trial the channel a panel watches
    and answers halts through."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend: expected one of {BACKENDS}, got {backend!r}")
    if not ((workers is None and backend == "ray") or (isinstance(workers, int) and workers >= 1)):
        raise ValueError(f"--workers: expected a positive integer, got {workers!r}")
    if operator_factory is not None and (workers != 1 or backend != "local"):
        raise ValueError("an operator panel watches one trial at a time: use --workers 1 with it")
    if address is not None and backend != "ray":
        raise ValueError("--address: names a Ray cluster; it needs --backend ray")
    store = CampaignStore(Path(out).resolve())  # workers elsewhere (Ray) see the same absolute path
    meta = None
    if store.exists():
        if not resume:
            raise ValueError(f"{out}: already holds a campaign; pass --resume to continue it or choose another --out")
        meta = store.read_campaign()
        _check_resumable(spec, meta, out)
    # Everything that can be wrong is checked before the first byte is written.
    provenance = check_artifacts(spec)
    if meta is not None and "provenance" in meta:
        check_same_artifacts(meta["provenance"], provenance, out)
    meta = {"name": spec.name, "experiment": spec.experiment, "spec": spec.to_json(), "config": str(spec.config),
            "provenance": provenance, "k": provenance["k"], "smd_threshold": provenance["smd_threshold"],
            "checkout": str(REPO_ROOT),  # the shipped copy's paths are made relative to it
            "created_at": (meta or {}).get("created_at", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())),
            "runs": (meta or {}).get("runs", [])}
    jobs, interrupted = plan(spec, store, resume)
    meta["runs"].append({"started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "workers": workers,
                         "backend": backend, "code": code_version(),
                         "trials_per_cell": spec.trials, "pending": len(jobs), "interrupted": interrupted})
    store.write_campaign(meta)
    store.clear_staging()
    for name in interrupted:
        log(f"re-running interrupted trial {name}")
    bar = _Progress(spec, store, progress)

    def commit(row: dict, staged: str) -> None:
        store.commit(row["cell"], row["trial"], Path(staged), row)
        bar.update(row)

    try:
        if backend == "ray":
            from reconvla_ur5.campaign.ray_backend import run_jobs

            run_jobs(spec, provenance, store.root, jobs, commit, address=address, workers=workers,
                     on_progress=bar.running)
        elif workers == 1 or len(jobs) <= 1:
            global _WORKER
            same = _WORKER is not None and {k: _WORKER.spec_json[k] for k in ("config", "overrides", "scorers")} \
                == {k: spec.to_json()[k] for k in ("config", "overrides", "scorers")}
            if not same:
                init_worker_process(die_with_parent=False)  # this is the campaign's own process
                _WORKER = _Worker(spec.to_json())
            for job in jobs:
                commit(*run_trial(job, operator_factory(job) if operator_factory else None))
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_init_worker, initargs=(spec.to_json(),))
            try:
                futures = [pool.submit(_pool_trial, job) for job in jobs]
                for fut in as_completed(futures):
                    commit(*fut.result())
            except BaseException:
                # Ctrl-C or a failed trial: stop now. Leaving the pool's context would
                # wait for every queued trial; the interrupted ones re-run on --resume.
                procs = list((pool._processes or {}).values())  # shutdown() forgets them
                pool.shutdown(wait=False, cancel_futures=True)
                for proc in procs:
                    proc.terminate()
                raise
            pool.shutdown()
    finally:
        bar.close()
        store.write_summary(meta)
    store.clear_staging()
    return store.rows()


def describe(spec: CampaignSpec, rows: list[dict]) -> str:
    """Per cell: successes / trials."""
    lines = [f"campaign {spec.name} ({spec.experiment}): {len(rows)} trials"]
    for cell in spec.cells:
        mine = [r for r in rows if r["cell"] == cell.id]
        ok = sum(bool(r["success"]) for r in mine)
        lines.append(f"  {cell.id}: {ok}/{len(mine)} successful")
    return "\n".join(lines)
