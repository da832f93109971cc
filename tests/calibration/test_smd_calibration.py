"""`calibrate smd`: μ/Σ against numpy, the quantile threshold against numpy.quantile, the
Youden path on a constructed labelled campaign, and malformed input that must write nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reconvla_ur5.jobs.calibrate import main
from reconvla_ur5.control.records import EpisodeResult, EpisodeWriter, StepRecord, write_json_atomic
from reconvla_ur5.reliability.smd import SMD
from reconvla_ur5.reliability.split import split_by_episode
from reconvla_ur5.conventions import canonical_quat_xyzw, tcp_pose_from_state

RIDGE = 1e-6


def _mahalanobis(states, mean, cov):
    diff = states - mean
    return np.sqrt(np.einsum("ij,ij->i", diff, np.linalg.solve(cov, diff.T).T))


def _episode_of_rows(demos_dir):
    from reconvla_ur5.policy.dataset import load_demos

    return load_demos(demos_dir, 1, cameras=()).episode_index


def _write_campaign(folder, episodes):
    """A campaign folder laid out as `reconvla-ur5 run --out` writes it. ``episodes``:
    (success, halted, states (T, 8) or None, recorded smd (T,) or None) per episode."""
    results = []
    for i, (success, halted, states, smd) in enumerate(episodes):
        writer = EpisodeWriter(folder / "episodes" / f"ep_{i:03d}")
        n = len(states) if states is not None else len(smd)
        for t in range(n):
            reported = None
            if states is not None:
                pose, grip = tcp_pose_from_state(states[t])
                reported = {"tcp_pose_base": pose.tolist(), "grip": grip}
            writer.step(StepRecord(step=t, robot_time_s=0.1 * t, mode="default",
                                   smd=None if smd is None else float(smd[t]),
                                   reported=reported))
        result = EpisodeResult(task="t", condition="nominal", mode="default", seed=i,
                               success=success, halted_by_smd=halted, protective_stop=False,
                               steps=n, end_reason="x", episode_dir=str(writer.folder))
        writer.finish(result)
        results.append(result.to_json())
    write_json_atomic(folder / "summary.json", {"episodes": results})
    return folder


@pytest.mark.parametrize("unit", ["state", "episode"])
def test_smd_holdout_quantile_matches_numpy(demos, tmp_path, unit):
    demos_dir, states = demos
    out = tmp_path / "smd"
    assert main(["smd", "--dataset", str(demos_dir), "--out", str(out), "--holdout", "0.25",
                 "--gamma", "0.95", "--seed", "4", "--unit", unit]) == 0
    smd = SMD.load(out)
    episodes = _episode_of_rows(demos_dir)
    fit, cal = split_by_episode(episodes, (0.75, 0.25), 4)
    assert set(episodes[fit]).isdisjoint(episodes[cal]) and len(set(episodes[cal])) == 3
    np.testing.assert_allclose(smd.mean, states[fit].mean(axis=0), rtol=1e-12, atol=1e-12)
    cov = np.cov(states[fit], rowvar=False, ddof=1)
    np.testing.assert_allclose(smd.chol @ smd.chol.T - RIDGE * np.eye(8), cov, rtol=1e-9,
                               atol=1e-12)
    d = _mahalanobis(states[cal], states[fit].mean(axis=0), cov + RIDGE * np.eye(8))
    if unit == "episode":  # each held-out episode's maximum
        d = np.array([d[episodes[cal] == e].max() for e in np.unique(episodes[cal])])
    assert smd.threshold == pytest.approx(np.quantile(d, 0.95), rel=1e-9)
    info = json.loads((out / "smd.json").read_text())["threshold_info"]
    assert info["method"] == "quantile" and info["gamma"] == 0.95 and info["unit"] == unit
    halted = json.loads((out / "report.json").read_text())["would_halt"]
    per_ep = [d[episodes[cal] == e].max() if unit == "state" else m
              for e, m in zip(np.unique(episodes[cal]), d)]
    assert halted["held-out demonstration episodes"]["would_halt"] == \
        sum(m > smd.threshold for m in per_ep)
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "report.md", "smd.json",
                                                     "smd.safetensors"]


def test_smd_campaign_quantile_recomputes_distances_from_reported_states(demos, tmp_path):
    demos_dir, states = demos
    rng = np.random.default_rng(1)
    visited = [states[rng.integers(0, len(states), 6)] + rng.normal(0, 0.01, (6, 8))
               for _ in range(4)]
    for v in visited:  # a canonical unit quaternion and a grip in range, as the loop sees them
        v[:, 3:7] = [canonical_quat_xyzw(q) for q in v[:, 3:7]]
        v[:, 7] = np.clip(v[:, 7], 0, 1)
    camp = _write_campaign(tmp_path / "camp", [(True, False, v, None) for v in visited[:3]]
                           + [(False, False, visited[3], None)])
    out = tmp_path / "smd"
    assert main(["smd", "--dataset", str(demos_dir), "--out", str(out), "--campaign",
                 str(camp)]) == 0
    smd = SMD.load(out)
    cov = np.cov(states, rowvar=False, ddof=1) + RIDGE * np.eye(8)
    np.testing.assert_allclose(smd.mean, states.mean(axis=0), rtol=1e-12, atol=1e-12)
    d = _mahalanobis(np.concatenate(visited), states.mean(axis=0), cov)
    assert smd.threshold == pytest.approx(np.quantile(d, 0.99), rel=1e-5)


def test_youden_on_a_labelled_campaign_picks_the_known_tau(demos, tmp_path):
    demos_dir, _ = demos
    # 10 successes peak at 1.0 … 1.9, 10 failures at 5.0, everything else low. Over the 100
    # step distances the 0.9-quantile (linear) is 1.9 + 0.1·(5.0 − 1.9) = 2.21: no success and
    # every failure above it (J = 1); at 0.8 every success is flagged, at 1.0 nothing is.
    low = [0.1, 0.2, 0.3, 0.4]
    eps = [(True, False, None, np.array(low + [1.0 + 0.1 * i])) for i in range(10)]
    eps += [(False, False, None, np.array(low + [5.0])) for _ in range(10)]
    eps += [(None, True, None, np.array([9.0])),   # halted: no outcome → left out
            (None, False, None, np.array([9.0]))]  # no outcome recorded → left out
    # Two campaign folders (run writes one per task/condition); the second one moved after
    # its run, so its summary's episode_dir paths are stale.
    camp = _write_campaign(tmp_path / "camp", eps[::2])
    _write_campaign(tmp_path / "before-move", eps[1::2]).rename(tmp_path / "camp2")
    out = tmp_path / "smd"
    assert main(["smd", "--dataset", str(demos_dir), "--out", str(out), "--campaign", str(camp),
                 str(tmp_path / "camp2"), "--method", "youden", "--campaign-distances", "recorded",
                 "--taus", "0.5:1.0:0.1"]) == 0
    smd = SMD.load(out)
    info = smd.threshold_info
    assert info["tau"] == pytest.approx(0.9)
    assert smd.threshold == pytest.approx(2.21) == info["t_s"]
    assert (info["J"], info["tpr"], info["fpr"]) == (1.0, 1.0, 0.0)
    assert info["campaign_episodes"] == 20 and len(info["campaign_excluded"]) == 2
    report = json.loads((out / "report.json").read_text())
    assert report["youden_curve"]["taus"] == pytest.approx([0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert report["youden_curve"]["j"][3] == -1.0 and report["youden_curve"]["j"][5] == 0.0
    png = (out / "youden_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def _break_summary(camp):
    (camp / "summary.json").write_text("{not json")


def _break_steps(camp):
    (camp / "episodes" / "ep_000" / "steps.jsonl").write_text('{"step": 0, "reported": {"grip": 0.5}}\n')


def _break_success(camp):
    s = json.loads((camp / "summary.json").read_text())
    s["episodes"][0]["success"] = "yes"
    (camp / "summary.json").write_text(json.dumps(s))


def _break_episode_dir(camp):
    (camp / "episodes" / "ep_001" / "steps.jsonl").unlink()


@pytest.mark.parametrize("breaker, needle", [
    (_break_summary, "summary.json: not valid JSON"),
    (_break_steps, "steps.jsonl:1: field 'reported'"),
    (_break_success, "field 'success' must be true, false or null"),
    (_break_episode_dir, "has no steps.jsonl"),
])
def test_malformed_campaign_gives_one_line_error_and_writes_nothing(demos, tmp_path, capsys,
                                                                    breaker, needle):
    demos_dir, states = demos
    camp = _write_campaign(tmp_path / "camp", [(True, False, states[:3], None),
                                               (False, False, states[3:6], None)])
    breaker(camp)
    out = tmp_path / "smd"
    assert main(["smd", "--dataset", str(demos_dir), "--out", str(out), "--campaign",
                 str(camp), "--method", "youden"]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["camp"]


def test_smd_dataset_missing_state_writes_nothing(make_demos, tmp_path, capsys):
    bad, _ = make_demos(tmp_path / "bad", episodes=2, length=2, drop=("observation.state",))
    out = tmp_path / "smd"
    assert main(["smd", "--dataset", str(bad), "--out", str(out)]) == 2
    assert "observation.state" in capsys.readouterr().err
    assert not out.exists()


def test_smd_threshold_from_another_demonstration_set(demos, make_demos, tmp_path):
    demos_dir, states = demos
    other_dir, other = make_demos(tmp_path / "other", episodes=3, length=4, seed=5)
    out = tmp_path / "smd"
    assert main(["smd", "--dataset", str(demos_dir), "--calibration-dataset", str(other_dir),
                 "--out", str(out)]) == 0
    smd = SMD.load(out)
    cov = np.cov(states, rowvar=False, ddof=1) + RIDGE * np.eye(8)
    np.testing.assert_allclose(smd.mean, states.mean(axis=0), rtol=1e-12, atol=1e-12)
    d = _mahalanobis(other, states.mean(axis=0), cov)
    assert smd.threshold == pytest.approx(np.quantile(d, 0.99), rel=1e-9)
    assert smd.threshold_info["n_calibration_episodes"] == 3
    assert smd.n_fit == len(states)
