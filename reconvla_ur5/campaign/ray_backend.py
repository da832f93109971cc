"""The campaign's trials on a Ray cluster (``campaign --backend ray``; the ``ray`` extra).

A pool of actors, one per CPU the campaign may use, each keeping a worker's state warm
between trials (the loaded policy, the extra CQR scorers; ``runner._Worker``), as the local
process pool does: the policy loads once per actor, not once per trial. The spec travels as
an object; every file a trial reads travels by path on storage every node shares and is
checked by content hash: an actor refuses to start unless the weights and artifacts
(``runner.check_artifacts``) and the configuration, checkpoint JSON, task files and twin
assets (:func:`content_hashes`) hash to what the driver saw.

Exactly once, crash-safe: a trial writes only to its own staging folder and marker in the
campaign folder (``store``), and only the driver commits a row. An actor killed mid-trial is
restarted by Ray and the trial retried there (``max_restarts`` / ``max_task_retries``); the
retry starts from a clean staging folder. A driver killed mid-campaign takes its actors with
it; ``--resume`` then re-runs the interrupted trials from their seeds, as with the local pool.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

MAX_RETRIES = 3  # per trial: method retries after a crash (the actor itself restarts as often as needed)


def content_hashes(spec) -> dict[str, str]:
    """sha256 of every file a trial reads besides the artifacts ``check_artifacts`` hashes: the
    loop configuration, the checkpoint's JSON, the task and condition files, the twin's assets
    (repository-relative names where they are in the checkout)."""
    from reconvla_ur5.campaign.runner import base_config, checkout_name
    from reconvla_ur5.files import REPO_ROOT, sha256_file

    files = [Path(spec.config)]
    ckpt = base_config(spec.to_json()).policy.checkpoint
    if ckpt is not None and ckpt.is_dir():
        files += sorted(ckpt.glob("*.json"))
    files += sorted((REPO_ROOT / "tasks").glob("*.toml")) + sorted((REPO_ROOT / "sim").glob("*"))

    return {checkout_name(f): sha256_file(f) for f in files if f.is_file()}


def check_same_files(expected: dict[str, str], here: dict[str, str]) -> None:
    """Refuse (``ValueError``, one line naming a file) when this node's files differ."""
    for path in sorted(set(expected) | set(here)):
        if expected.get(path) != here.get(path):
            what = "missing here" if path not in here else "missing on the driver" if path not in expected \
                else f"sha256 {here[path][:12]}… here, {expected[path][:12]}… on the driver"
            raise ValueError(f"ray worker {_node_ip()}: {path} differs from the driver's ({what}); every node "
                             f"must see the same checkout and artifacts (docs/campaigns.md)")


def _trial_runner_class():
    import ray

    @ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=MAX_RETRIES)
    class TrialRunner:
        """One warm worker: the set-up of a local pool worker, plus the provenance check."""

        def __init__(self, spec, provenance: dict, files: dict[str, str], root: str):
            import os

            from reconvla_ur5.policy.compact_config import FAST_ENV

            # The compact policy's traced graphs hung an actor that Ray restarted after a crash
            # (tests/campaign/test_ray_backend.py): no tracing here. A checkpoint's ONNX graphs
            # serve as in a local worker; without them the eager modules give the traced graphs'
            # results bit for bit, so the trials are the local ones either way.
            os.environ[FAST_ENV] = "onnx"
            self._args = (spec, provenance, files, root)

        def check(self) -> int:
            """Refuse (``ValueError``) to run on files other than the driver's, then load the
            worker's state; the process id. A method, not the constructor: Ray hands a
            method's exception back as itself, a constructor's only as text."""
            import os

            from reconvla_ur5.campaign import runner

            spec, provenance, files, root = self._args
            try:
                runner.check_same_artifacts(provenance, runner.check_artifacts(spec), Path(root))
            except ValueError as err:
                raise ValueError(f"ray worker {_node_ip()}: {err}") from None
            check_same_files(files, content_hashes(spec))
            runner._init_worker(spec.to_json())
            return os.getpid()

        def run(self, job: dict) -> tuple[dict, str]:
            from reconvla_ur5.campaign import runner
            from reconvla_ur5.campaign.spec import Cell
            from reconvla_ur5.campaign.store import CampaignStore, trial_name

            if runner._WORKER is None:  # a restarted actor: Ray ran the constructor, not check()
                self.check()

            # a retry after a crash starts clean: the staging folder is this trial's alone
            name = trial_name(Cell(**job["cell"]).id, job["index"])
            shutil.rmtree(CampaignStore(job["root"]).staging / f"{name}.{job['token']}", ignore_errors=True)
            row, staged = runner.run_trial(job)
            row["worker"] = {"backend": "ray", "node": _node_ip()}
            return row, staged

    return TrialRunner


def _node_ip() -> str:
    import ray

    return ray.util.get_node_ip_address()


def connect(address: str | None, workers: int | None) -> bool:
    """Join the cluster at ``address`` (``auto``, ``ray://host:10001``, ``host:6379``), or start
    a local one with ``workers`` CPUs (never joining one that ``RAY_ADDRESS`` names by
    accident); a session this process already has is used as it is. Whether this call
    started the session."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address="local", num_cpus=workers or None, include_dashboard=False, log_to_driver=False)
    return True


def actor_count(workers: int | None) -> int:
    """``workers`` actors (those the cluster cannot place yet wait for its workers, or the
    autoscaler), else one per CPU the cluster has now."""
    import ray

    if workers:
        return workers
    cpus = int(ray.cluster_resources().get("CPU", 0))
    if cpus < 1:
        raise ValueError("ray: the cluster has no CPU yet; start its workers first or give --workers N "
                         "(the actors wait for room)")
    return cpus


def run_jobs(spec, provenance: dict, root: Path, jobs: list[dict], commit: Callable[[dict, str], None],
             *, address: str | None = None, workers: int | None = None,
             on_progress: Callable[[int, int], None] | None = None) -> None:
    """Run ``jobs`` on actors and ``commit(row, staged)`` each result on this side as it comes;
    ``on_progress(done, running)`` after each. Raises the first trial error after retries
    (the store stays consistent: ``--resume`` goes on from there)."""
    import ray
    from ray.util import ActorPool

    if not jobs:
        return
    started = connect(address, workers)
    try:
        n = min(actor_count(workers), len(jobs))
    except ValueError:
        if started:
            ray.shutdown()
        raise
    runner_cls = _trial_runner_class()
    files = content_hashes(spec)
    actors = [runner_cls.remote(spec, provenance, files, str(root)) for _ in range(n)]
    try:
        ray.get([a.check.remote() for a in actors])  # a refused provenance surfaces here, before any trial
        pool = ActorPool(actors)
        done = 0
        for row, staged in pool.map_unordered(lambda actor, job: actor.run.remote(job), jobs):
            commit(row, staged)
            done += 1
            if on_progress is not None:
                on_progress(done, min(n, len(jobs) - done))
    except ray.exceptions.RayActorError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConnectionError(f"ray: a trial failed after {MAX_RETRIES} retries: {first}") from None
    except ray.exceptions.RayTaskError as err:
        cause = err.cause if getattr(err, "cause", None) is not None else err
        if isinstance(cause, ValueError):  # a refused provenance or a bad spec: the worker's own message
            raise ValueError(str(cause)) from None
        raise
    finally:
        for a in actors:
            ray.kill(a)
        if started:
            ray.shutdown()
