"""``reconvla-ur5 campaign``: end to end on the twin, the kill-and-resume guarantee, refusals."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support.cells import LATENT
from support.policy_server import free_port

from reconvla_ur5 import cli
from reconvla_ur5.calibration.smd import read_campaign
from reconvla_ur5.campaign import runner
from reconvla_ur5.campaign.spec import Cell, load_spec, trial_seed
from reconvla_ur5.campaign.store import CampaignStore
from reconvla_ur5.conventions import action_from_target
from reconvla_ur5.envs import task_env
from reconvla_ur5.envs.expert import ScriptedExpert
from reconvla_ur5.policy.protocol import Candidates

REPO = Path(__file__).resolve().parents[2]


def _rows(out):
    return CampaignStore(out).rows()


def test_two_trials_per_cell_end_to_end(cell, helpers, tmp_path, capsys):
    _, write_spec = helpers
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml",
                      extra=f'[scorers]\ncqr_cos = "{cell / "cqr-cos"}"\n')
    out = tmp_path / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    assert "0/2 successful" in capsys.readouterr().out
    rows = _rows(out)
    cells = {c.id for c in load_spec(spec).cells}
    assert {(r["cell"], r["trial"]) for r in rows} == {(c, i) for c in cells for i in (0, 1)}
    for r in rows:
        assert r["seed"] == trial_seed(7, Cell(**r["cell_axes"]), r["trial"]) and r["attempt"] == 1
        # Three decisions cannot finish the task: a failure, and the verdict says it ran out of steps.
        assert r["steps"] == 3 and r["k"] == 3 and r["success"] is False
        assert r["end_reason"].startswith("max_steps (") and r["end_reason"].endswith(")"), r["end_reason"]
        folder = out / r["episode_dir"]
        assert len((folder / "steps.jsonl").read_text().splitlines()) == 3
        assert json.loads((folder / "episode.json").read_text())["seed"] == r["seed"]
        assert set(r["scores"]) >= {"smd", "cqr_chosen", "A-PI", "A-VI", "A-AI", "cqr_cos"}
        # The variant scores the executed candidate: one value per decision.
        per = json.loads((folder / "scores.json").read_text())["per_decision"]["cqr_cos"]
        assert len(per) == 3 and r["scores"]["cqr_cos"]["max"] == pytest.approx(max(per))
        # Closed-loop coverage labels: the expert's label beside the executed candidate's bound (the loop's
        # own record of that bound in steps.jsonl), one per decision.
        cov = json.loads((folder / "scores.json").read_text())["coverage"]
        steps = [json.loads(line) for line in (folder / "steps.jsonl").read_text().splitlines()]
        assert cov["bound"] == [st["cqr_bounds"][st["chosen_index"]] for st in steps]
        assert all(np.isfinite(cov["error"])) and min(cov["error"]) >= 0
        assert r["coverage"]["decisions"] == 3 and r["coverage"]["problem"] is None
        assert r["coverage"]["covered"] == sum(e <= b for e, b in zip(cov["error"], cov["bound"]))
    # Paired: trial i of every mode runs the same scene and noise seed, and different trials do not.
    by_trial = {i: {r["seed"] for r in rows if r["trial"] == i} for i in (0, 1)}
    assert all(len(v) == 1 for v in by_trial.values()) and by_trial[0] != by_trial[1]
    cqr_rows = [r for r in rows if r["mode"] == "cqr"]
    assert all(r["scores"]["cqr_chosen"]["max"] is not None for r in cqr_rows)
    # summary.json is run --out's layout: the SMD calibration reads a campaign like a run.
    assert len(read_campaign(out, distances="recorded").ids) == 4
    assert not list(out.rglob("*.tmp")) and not list((out / "running").glob("*"))
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["provenance"]["policy"]["sha256"] and meta["provenance"]["cqr"]["sha256"]
    # A finished campaign is not run again into the same folder by accident ...
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    # ... and resuming it runs nothing; more trials per cell add trials, the old ones stay.
    before = {(r["cell"], r["trial"]): r["wall_s"] for r in rows}
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--resume", "--quiet",
                     "--trials-per-cell", "3"]) == 0
    after = _rows(out)
    assert len(after) == 6 and all(before[(r["cell"], r["trial"])] == r["wall_s"] for r in after if r["trial"] < 2)


class _Oracle:
    """The scripted expert as the campaign's policy: it reads the trial's scene (privileged
    state) and proposes its next action as all K candidates, latents of the cell's width.
    ``stuck_at``: from that phase on it holds the arm where it is, gripper closed."""

    chunk_size, latent_dim = 1, LATENT

    def __init__(self):
        self.env, self.stuck_at, self.expert = None, None, None

    def reset(self):
        self.expert = None

    def sample(self, observation, k, generator):
        robot = self.env.arm.read()
        state = self.env.privileged_state(robot)
        if self.expert is None:
            self.expert = ScriptedExpert(self.env.task)
            self.expert.reset(state)
        if self.expert.phase == self.stuck_at:
            target, grip = robot.tcp_pose_base, 1.0
        else:
            target, grip = self.expert.act(state)
        a = action_from_target(robot.tcp_pose_base, target, grip)
        return Candidates(np.tile(a, (k, 1, 1)), np.zeros((k, 1, self.latent_dim), np.float32),
                          {"prefix": 0.0, "denoise": 0.0, "total": 0.0})


def test_success_is_the_tasks_verdict(cell, helpers, tmp_path, monkeypatch):
    """A campaign trial driven by the scripted expert must be a success; the same expert
    stuck holding the object at the goal (the relation holds, the object is never released)
    must not be, and its end reason names the rule it failed."""
    _, write_spec = helpers
    oracle = _Oracle()

    class Env(task_env.TaskEnv):
        def __init__(self, cfg):
            super().__init__(cfg)
            oracle.env = self

    class Worker(runner._Worker):
        def __init__(self, spec_json):
            super().__init__(spec_json)
            self.policy = oracle

    monkeypatch.setattr(task_env, "TaskEnv", Env)
    monkeypatch.setattr(runner, "_Worker", Worker)
    monkeypatch.setattr(runner, "_WORKER", None)
    spec = write_spec(tmp_path / "ok.toml", cell / "sim.toml", trials=1, max_steps=150, modes=("default",))
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(tmp_path / "ok"), "--quiet"]) == 0
    (ok,) = _rows(tmp_path / "ok")
    assert ok["success"] is True and ok["end_reason"] == "success" and ok["steps"] < 150, ok["end_reason"]
    oracle.stuck_at = "release"
    spec = write_spec(tmp_path / "held.toml", cell / "sim.toml", trials=1, max_steps=ok["steps"] + 5,
                      modes=("default",))
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(tmp_path / "held"), "--quiet"]) == 0
    (held,) = _rows(tmp_path / "held")
    assert held["seed"] == ok["seed"] and held["success"] is False
    assert held["end_reason"].startswith("max_steps (not released"), held["end_reason"]


def test_workers_run_trials_in_processes(cell, helpers, tmp_path):
    _, write_spec = helpers
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml", modes=("default", "random"))
    out = tmp_path / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--workers", "2", "--quiet"]) == 0
    rows = _rows(out)
    assert len(rows) == 4 and len({r["seed"] for r in rows}) == 2  # paired: one seed per trial index
    # Same seeds as one worker gives: a trial is a function of its seed.
    out1 = tmp_path / "out1"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out1), "--quiet"]) == 0
    by = {(r["cell"], r["trial"]): r for r in _rows(out1)}
    for r in rows:
        assert r["seed"] == by[(r["cell"], r["trial"])]["seed"]
        assert r["scores"]["smd"] == pytest.approx(by[(r["cell"], r["trial"])]["scores"]["smd"])


def _wait_mid_trial(out: Path, proc, timeout_s=90.0) -> dict:
    """Wait until a trial is in progress (marker written, at least one step recorded) with at
    least one trial already committed; return its marker."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        markers = list((out / "running").glob("*.json")) if (out / "running").is_dir() else []
        if markers and list((out / "results").glob("*/*.json")):
            name = markers[0].stem
            steps = list((out / "staging").glob(f"{name}.*/steps.jsonl"))
            if steps and len(steps[0].read_text().splitlines()) >= 2:
                try:
                    return json.loads(markers[0].read_text()) | {"name": name}
                except json.JSONDecodeError:
                    pass
        time.sleep(0.05)
    raise AssertionError("no trial reached mid-episode in time")


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM-panel"])
def test_killed_or_signalled_mid_trial_then_resume(cell, helpers, tmp_path, how):
    # SIGKILL: nothing can be written. SIGTERM to campaign --panel: the loop (on the panel's
    # thread) ends the trial safely, but an interrupted trial is no result and is not committed.
    _, write_spec = helpers
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=3, max_steps=25, modes=("default",))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "reconvla_ur5.cli", "campaign", "--spec", str(spec), "--out", str(out), "--quiet"]
    panel = ["--panel", "--panel-port", str(free_port()), "--panel-autostart"] if how == "SIGTERM-panel" else []
    proc = subprocess.Popen(cmd + panel, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    try:
        marker = _wait_mid_trial(out, proc)
        os.kill(proc.pid, signal.SIGKILL if how == "SIGKILL" else signal.SIGTERM)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    if how == "SIGTERM-panel":
        err = proc.stderr.read().decode()
        assert code == 128 + signal.SIGTERM and "Traceback" not in err, err
        assert err.strip().splitlines()[-1] == "reconvla-ur5 campaign: interrupted by signal SIGTERM; the arm is stopped"
    else:
        assert code == -signal.SIGKILL
    committed = {(r["cell"], r["trial"]) for r in _rows(out)}
    assert (marker["cell"], marker["index"]) not in committed
    assert list((out / "staging").glob(f"{marker['name']}.*"))  # the partial episode is there ...
    res = subprocess.run(cmd + ["--resume"], cwd=REPO, capture_output=True, text=True, timeout=300, check=False,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert res.returncode == 0, res.stderr
    assert f"re-running interrupted trial {marker['name']}" in res.stdout
    rows = _rows(out)
    keys = [(r["cell"], r["trial"]) for r in rows]
    cell_id = load_spec(spec).cells[0].id
    assert sorted(keys) == [(cell_id, i) for i in range(3)]  # every trial, none twice
    again = next(r for r in rows if r["trial"] == marker["index"])
    assert again["seed"] == marker["seed"] == trial_seed(7, load_spec(spec).cells[0], marker["index"]) and again["attempt"] == 2
    assert all(r["attempt"] == 1 for r in rows if r["trial"] != marker["index"])
    # ... and gone after the resume; one episode folder per trial, each complete.
    assert not (out / "staging").exists() and not list((out / "running").glob("*"))
    folders = sorted(p.name for p in (out / "episodes").iterdir())
    assert len(folders) == 3 and all((out / "episodes" / f / "episode.json").is_file() for f in folders)
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["episodes"]) == 3


def test_malformed_spec_is_named_and_nothing_written(cell, helpers, tmp_path, capsys):
    _, write_spec = helpers
    out = tmp_path / "out"
    cases = {
        "not toml": "name = [",
        "unknown task": write_spec(tmp_path / "a.toml", cell / "sim.toml").read_text().replace(
            '"wipes_near_red_cup"', '"no_such_task"'),
        "bad mode": write_spec(tmp_path / "b.toml", cell / "sim.toml").read_text().replace('"cqr"', '"best"'),
        "zero trials": write_spec(tmp_path / "c.toml", cell / "sim.toml").read_text().replace(
            "trials = 2", "trials = 0"),
        "unknown key": write_spec(tmp_path / "d.toml", cell / "sim.toml").read_text() + "colour = 1\n",
        "bad override": write_spec(tmp_path / "e.toml", cell / "sim.toml").read_text().replace(
            "decision_timeout_s = 120.0", "decision_timeout_s = -1.0"),
    }
    expect = {"not toml": "not valid TOML", "unknown task": "no_such_task", "bad mode": "'best'",
              "zero trials": "trials", "unknown key": "colour", "bad override": "decision_timeout_s"}
    for name, text in cases.items():
        path = tmp_path / "bad.toml"
        path.write_text(text)
        assert cli.main(["campaign", "--spec", str(path), "--out", str(out), "--quiet"]) == 2, name
        err = capsys.readouterr().err
        assert str(path) in err and expect[name] in err and err.count("\n") == 1, (name, err)
        assert not out.exists()


def test_wrong_width_artifact_is_named_and_nothing_written(helpers, tmp_path, capsys):
    make_cell, write_spec = helpers
    (tmp_path / "bad").mkdir()
    bad = make_cell(tmp_path / "bad", cqr_width=20)
    spec = write_spec(tmp_path / "spec.toml", bad / "sim.toml")
    out = tmp_path / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(bad / "cqr" / "cqr.json") in err and "feature width 20" in err and "39" in err
    assert not out.exists()


def test_trial_seeds_pair_modes_and_separate_scenes():
    scenes = [Cell(t, c) for t in ("a", "b") for c in ("standard", "lighting")]
    seeds = {trial_seed(0, c, i) for c in scenes for i in range(250)}
    assert len(seeds) == 1000 and all(0 <= s < 2**31 for s in seeds)
    a = Cell("a", "standard", "default", False, "enforce")
    assert trial_seed(0, a, 3) == trial_seed(0, a, 3) != trial_seed(1, a, 3)
    # mode, gate and safety setting do not change the seed: those cells are compared paired
    for other in (Cell("a", "standard", "cqr", True, "observe"), Cell("a", "standard")):
        assert trial_seed(0, other, 3) == trial_seed(0, a, 3)


@pytest.mark.parametrize("path", sorted(p for p in (REPO / "campaigns").glob("*.toml") if p.name != "claims.toml"),
                         ids=lambda p: p.stem)
def test_shipped_specs_parse(path):
    spec = load_spec(path)
    assert spec.cells and spec.trials >= 15 and spec.config.is_file()
    assert spec.overrides["loop"]["decision_timeout_s"] >= 60
    ids = [c.id for c in spec.cells]
    assert len(set(ids)) == len(ids)


def test_shipped_spec_sizes():
    sel = load_spec(REPO / "campaigns" / "action_selection.toml")
    assert len(sel.cells) == 16 and sel.trials == 30 and sel.k == 10
    shift = load_spec(REPO / "campaigns" / "distribution_shift.toml")
    assert len(shift.cells) == 24 and shift.trials == 15
    edge = load_spec(REPO / "campaigns" / "workspace_edge.toml")
    assert {c.smd_gate for c in edge.cells} == {False, True} and {c.safety for c in edge.cells} == {"observe"}
    assert np.all([c.task == "wipes_near_red_cup_edge" for c in edge.cells])


def test_resume_refuses_changed_calibration(helpers, tmp_path, capsys):
    make_cell, write_spec = helpers
    cell = make_cell(tmp_path / "c")
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=1, max_steps=2, modes=("default",))
    out = tmp_path / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    smd = json.loads((cell / "smd" / "smd.json").read_text())
    (cell / "smd" / "smd.json").write_text(json.dumps({**smd, "threshold": 7.0}))  # a recalibrated threshold
    before = (out / "campaign.json").read_text()
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--resume", "--trials-per-cell", "2",
                     "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "smd artifacts changed" in err and err.count("\n") == 1
    assert (out / "campaign.json").read_text() == before and len(_rows(out)) == 1


@pytest.mark.parametrize("edit", ["loop config", "policy config"])
def test_resume_refuses_changed_inputs(helpers, tmp_path, capsys, edit):
    """Every file a trial reads is hashed: an edited loop configuration or policy config.json
    (same paths) would mix trials of two set-ups in one campaign."""
    make_cell, write_spec = helpers
    cell = make_cell(tmp_path / "c")
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=1, max_steps=2, modes=("default",))
    out = tmp_path / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["runs"][0]["code"] and str(cell / "sim.toml") in meta["provenance"]["files"]
    target = cell / "sim.toml" if edit == "loop config" else cell / "ckpt" / "config.json"
    if edit == "loop config":
        target.write_text(target.read_text().replace('mode = "enforce"', 'mode = "observe"', 1))
    else:
        target.write_text(json.dumps({**json.loads(target.read_text()), "num_steps": 4}))
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--resume", "--trials-per-cell", "2",
                     "--quiet"]) == 2
    err = capsys.readouterr().err
    assert target.name in err and "changed since this campaign started" in err and err.count("\n") == 1
    assert len(_rows(out)) == 1


def test_a_row_without_its_episode_is_rerun_and_not_reported(cell, helpers, tmp_path, capsys):
    _, write_spec = helpers
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=2, max_steps=2, modes=("default",))
    out = tmp_path / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    lost = next(r for r in _rows(out) if r["trial"] == 1)
    shutil.rmtree(out / lost["episode_dir"])
    assert cli.main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert lost["episode_dir"] in err and "--resume" in err and err.count("\n") == 1
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--resume", "--quiet"]) == 0
    again = next(r for r in _rows(out) if r["trial"] == 1)
    assert again["attempt"] == 2 and again["seed"] == lost["seed"] and (out / again["episode_dir"]).is_dir()
    assert cli.main(["report", str(out)]) == 0


def test_ctrl_c_stops_a_multi_worker_campaign(cell, helpers, tmp_path):
    """Ctrl-C ends the campaign within seconds — the trials still queued do not run first — and
    --resume completes it."""
    _, write_spec = helpers
    spec = write_spec(tmp_path / "spec.toml", cell / "sim.toml", trials=8, max_steps=25, modes=("default",))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "reconvla_ur5.cli", "campaign", "--spec", str(spec), "--out", str(out), "--quiet",
           "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    try:
        _wait_mid_trial(out, proc, timeout_s=180)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = proc.stderr.read().decode()
    assert proc.returncode == 130, err
    assert "continue with --resume" in err and "Traceback" not in err
    assert len(_rows(out)) < 8  # it stopped; the queue was not drained
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--resume", "--quiet"]) == 0
    assert sorted(r["trial"] for r in _rows(out)) == list(range(8))
