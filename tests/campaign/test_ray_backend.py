"""``campaign --backend ray`` on a real local Ray cluster: the same rows as the local pool, a
worker killed mid-trial retried and recorded once, a killed driver resumed, refused provenance.

Each ``run_campaign(backend="ray")`` starts and stops a local cluster (``ray_backend.connect``),
which costs seconds on two cores: the tests are few and each does several checks."""

import copy
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from reconvla_ur5 import cli
from reconvla_ur5.campaign import ray_backend, runner
from reconvla_ur5.campaign.runner import run_campaign
from reconvla_ur5.campaign.spec import Cell, load_spec, trial_seed
from reconvla_ur5.campaign.store import CampaignStore, trial_name

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "MUJOCO_GL": "egl"}
TIMING = ("decision_ms", "wall_s", "episode_dir", "worker")  # may differ between backends and runs


def _strip(row: dict, *also: str) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING + also}


def _actions(out: Path, row: dict) -> list:
    lines = (out / row["episode_dir"] / "steps.jsonl").read_text().splitlines()
    return [json.loads(line).get("action") for line in lines]


def _by_trial(rows: list[dict]) -> dict:
    keys = [(r["cell"], r["trial"]) for r in rows]
    assert len(keys) == len(set(keys)), f"a trial recorded twice: {keys}"
    return dict(zip(keys, rows))


def _alive(pid: int) -> bool:
    """Running and not a zombie (a container's init may not reap the orphans of a dead raylet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _is_trial_runner(pid: int) -> bool:
    """The pid is a live Ray actor process of this backend (never kill a reused pid)."""
    try:
        return _alive(pid) and b"TrialRunner" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _wait(predicate, timeout_s: float, what: str, poll_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(poll_s)
    raise AssertionError(f"timed out waiting for {what}")


def _mid_trial(store: CampaignStore, *, since: float = 0.0, min_steps: int = 2) -> dict | None:
    """A trial in progress (its marker written after ``since``, ``min_steps`` steps staged) on a
    live Ray actor: its marker plus its name, else None."""
    for path in sorted(store.running.glob("*.json")) if store.running.is_dir() else []:
        try:
            marker = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # being written
        if marker.get("started_at", 0) < since or not _is_trial_runner(marker.get("pid", -1)):
            continue
        for steps in store.staging.glob(f"{path.stem}.*/steps.jsonl"):
            try:
                if len(steps.read_text().splitlines()) >= min_steps:
                    return marker | {"name": path.stem}
            except OSError:
                pass
    return None


def _kill_session_leftovers(driver_pid: int, since: float) -> None:
    """SIGKILL what a SIGKILLed driver's local Ray session leaves behind (its dashboard and
    runtime-env agents outlive the raylet): the processes holding files of the session folder
    this driver created (``session_<date>_<pid>``)."""
    sessions = [s for s in Path("/tmp/ray").glob(f"session_*_{driver_pid}") if s.stat().st_mtime >= since - 1]
    if not sessions:
        return
    mine = os.getpid()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) in (mine, driver_pid):
            continue
        try:
            links = [os.readlink(fd) for fd in (proc / "fd").iterdir()]
        except OSError:
            continue
        if any(link.startswith(str(s) + "/") for s in sessions for link in links):
            try:
                os.kill(int(proc.name), signal.SIGKILL)
            except OSError:
                pass


def test_ray_rows_equal_local_rows(cell, helpers, tmp_path):
    _, write_spec = helpers
    spec = load_spec(write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=3, max_steps=3))
    assert len(spec.cells) == 2
    local = run_campaign(spec, tmp_path / "local", progress=False)
    ray_out = tmp_path / "ray"
    rows = run_campaign(spec, ray_out, backend="ray", workers=2, progress=False)
    expected = _by_trial(local)
    got = _by_trial(rows)
    assert len(got) == len(spec.cells) * spec.trials == 6 and set(got) == set(expected)
    for key, row in got.items():
        assert row["seed"] == trial_seed(spec.seed, Cell(**row["cell_axes"]), key[1]) and row["attempt"] == 1
        assert row["worker"]["backend"] == "ray" and row["worker"]["node"]
        assert "worker" not in expected[key]
        assert _strip(row) == _strip(expected[key]), key
        assert _actions(ray_out, row) == _actions(tmp_path / "local", expected[key]), key
        assert len(_actions(ray_out, row)) == 3 and all(a is not None for a in _actions(ray_out, row))
    assert _by_trial(CampaignStore(ray_out).rows()) == got  # what is on disk is what was returned
    meta = json.loads((ray_out / "campaign.json").read_text())
    assert [(r["backend"], r["workers"], r["pending"]) for r in meta["runs"]] == [("ray", 2, 6)]
    assert len(json.loads((ray_out / "summary.json").read_text())["episodes"]) == 6
    assert not (ray_out / "staging").exists() and not list((ray_out / "running").glob("*"))
    assert sorted(p.name for p in (ray_out / "episodes").iterdir()) == sorted(
        trial_name(c, i) for c, i in got)


def test_killed_driver_resumes_and_killed_worker_is_retried(cell, helpers, tmp_path):
    """A SIGKILLed driver takes its actors with it and ``--resume`` on Ray finishes the campaign;
    during the resume a worker SIGKILLed mid-trial is restarted by Ray, its trial retried and
    recorded once, with the row the local backend gives that trial."""
    _, write_spec = helpers
    spec_path = write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=3, max_steps=40)
    spec = load_spec(spec_path)
    out = tmp_path / "out"
    store = CampaignStore(out)

    # 1. the driver, SIGKILLed once a row is committed and another trial is under way
    cmd = [sys.executable, "-m", "reconvla_ur5.cli", "campaign", "--spec", str(spec_path), "--out", str(out),
           "--backend", "ray", "--workers", "2", "--quiet"]
    started = time.time()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV)
    try:
        def ready():
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            return store.rows() and _mid_trial(store, min_steps=1)

        _wait(ready, 150, "a committed row and a trial in progress")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        actors = {m["pid"] for m in store.markers().values() if "pid" in m}
        assert actors
        _wait(lambda: not any(_alive(p) for p in actors), 30, "the dead driver's actors to exit")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        proc.stderr.close()
        _kill_session_leftovers(proc.pid, started)
    done = {(r["cell"], r["trial"]) for r in store.rows()}
    interrupted = {n for n in store.markers() if n not in {trial_name(c, i) for c, i in done}}
    assert 1 <= len(done) < 6 and interrupted

    # 2. the resume on Ray, in this process; a worker SIGKILLed mid-trial once
    logs: list[str] = []
    resumed_at = time.time()
    with ThreadPoolExecutor(1) as pool:
        fut = pool.submit(run_campaign, spec, out, resume=True, backend="ray", workers=2, progress=False,
                          log=logs.append)

        def victim():
            if fut.done():
                fut.result()  # a failure: raise it here
                raise AssertionError("the resumed campaign ended before a worker could be killed")
            return _mid_trial(store, since=resumed_at)

        marker = _wait(victim, 150, "a resumed trial in progress")
        os.kill(marker["pid"], signal.SIGKILL)
        staged = list(store.staging.glob(f"{marker['name']}.*/steps.jsonl"))
        assert staged and len(staged[0].read_text().splitlines()) < 40  # killed mid-episode
        rows = fut.result(timeout=240)
    assert not _alive(marker["pid"])

    got = _by_trial(rows)
    assert sorted(got) == sorted((c.id, i) for c in spec.cells for i in range(3))  # every trial, once
    assert sorted(f"re-running interrupted trial {n}" for n in interrupted) == sorted(logs)
    for (cell_id, i), row in got.items():
        again = trial_name(cell_id, i) in interrupted
        assert row["attempt"] == (2 if again else 1) and row["seed"] == trial_seed(spec.seed, Cell(**row["cell_axes"]), i)
    meta = json.loads((out / "campaign.json").read_text())
    assert [r["backend"] for r in meta["runs"]] == ["ray", "ray"]
    assert sorted(meta["runs"][1]["interrupted"]) == sorted(interrupted)
    assert all(r["worker"]["backend"] == "ray" for r in rows)

    # the killed worker's trial: Ray's retry (same job, same attempt), the local backend's row
    row = got[(marker["cell"], marker["index"])]
    assert row["attempt"] == marker["attempt"] and row["seed"] == marker["seed"]
    mode = next(c.mode for c in spec.cells if c.id == marker["cell"])
    twin_spec = load_spec(write_spec(tmp_path / "twin.toml", cell / "sim.toml", trials=marker["index"] + 1,
                                     max_steps=40, modes=(mode,)))
    twin = _by_trial(run_campaign(twin_spec, tmp_path / "twin", progress=False))[(marker["cell"], marker["index"])]
    assert _strip(row, "attempt") == _strip(twin, "attempt")
    assert _actions(out, row) == _actions(tmp_path / "twin", twin) and len(_actions(out, row)) == row["steps"]

    # no leftovers: one complete episode per trial
    assert not (out / "staging").exists() and not list((out / "running").glob("*"))
    assert sorted(p.name for p in (out / "episodes").iterdir()) == sorted(trial_name(c, i) for c, i in got)
    assert all((out / r["episode_dir"] / "episode.json").is_file() for r in rows)
    assert len(json.loads((out / "summary.json").read_text())["episodes"]) == 6


def test_workers_refuse_other_provenance(cell, helpers, tmp_path):
    _, write_spec = helpers
    spec = load_spec(write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=1, modes=("default",)))
    provenance = runner.check_artifacts(spec)
    altered = copy.deepcopy(provenance)
    weights = sorted(altered["policy"]["sha256"])[0]
    altered["policy"]["sha256"][weights] = "0" * 64
    store = CampaignStore(tmp_path / "out")
    jobs, _ = runner.plan(spec, store, resume=False)
    committed = []

    def commit(row, staged):
        committed.append(row)
        store.commit(row["cell"], row["trial"], Path(staged), row)

    try:
        ray_backend.run_jobs(spec, altered, store.root, jobs, commit, workers=1)
    except ValueError as err:
        message = str(err)
    except Exception as err:  # noqa: BLE001 - the type is what is checked
        pytest.fail(f"expected a ValueError naming the mismatch, got {type(err).__name__}: {str(err)[:300]}")
    else:
        pytest.fail("the workers ran on a checkpoint other than the driver's")
    assert "policy" in message and "changed" in message and "0" * 64 in message
    assert "\n" not in message.strip()
    assert committed == [] and store.rows() == [] and not list(store.results.glob("**/*.json"))


def test_cli_refuses_ray_only_and_local_only_options(cell, helpers, tmp_path, capsys):
    _, write_spec = helpers
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml")
    out = tmp_path / "out"
    base = ["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]
    for extra, expect in ((["--address", "127.0.0.1:6379"], "--backend ray"),
                          (["--panel", "--backend", "ray"], "--panel")):
        assert cli.main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("reconvla-ur5 campaign: ") and err.count("\n") == 1 and expect in err, (extra, err)
        assert not out.exists()
