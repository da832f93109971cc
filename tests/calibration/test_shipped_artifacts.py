"""The shipped calibration artifacts (``calibration/sim/``): their headline figures recomputed
from what the artifacts themselves store, with formulas written here (exact conformal rank,
scipy's Wilson interval, the Youden rule from its definition), and the figures the README
quotes checked against them.

Not recomputable from the repository: the CQR offset as an order statistic and the SMD
threshold as a quantile need D_τ's conformity scores and the calibration states' distances,
which are not stored (their inputs live in the ignored ``data/`` folder); what is checked
instead is what the stored summaries imply about them.
"""

import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest

from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD
from reconvla_ur5.reliability.split import split_by_episode

SIM = Path(__file__).resolve().parents[2] / "calibration" / "sim"
README = (SIM / "README.md").read_text()


def _json(path):
    return json.loads((SIM / path).read_text())


def _wilson(k, n):
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return [ci.low, ci.high]


@pytest.mark.parametrize("name", ["cqr", "cqr-cos", "cqr-piw"])
def test_cqr_coverage_and_offset(name):
    cfg, rep = _json(f"{name}/cqr.json"), _json(f"{name}/coverage.json")
    splits, d_tau = rep["splits"], rep["d_tau"]
    n_cal, alpha, offset = cfg["n_cal"], cfg["alpha"], cfg["offset"]
    # The report describes this artifact (the model the loop loads).
    model = CQR.load(SIM / name)
    assert rep["model"]["offset"] == offset == model.offset and rep["model"]["n_cal"] == n_cal
    assert model.feature_width == d_tau["latent_dim"] + 7 == rep["policy"]["latent_dim"] + 7
    # D_τ: every observation × every noise seed, split by whole episodes: 24 / 8 / 8 of the 40
    # (the fractions), a partition of the episodes, and the split the stored seed gives.
    assert d_tau["rows"] == d_tau["observations"] * d_tau["seeds"]
    eps = rep["split_episodes"]
    assert sorted(e for split in eps.values() for e in split) == list(range(d_tau["episodes"]))
    assert [len(eps[s]) for s in ("train", "calibration", "test")] == \
        [round(f * d_tau["episodes"]) for f in rep["split_fractions"]]
    again = split_by_episode(np.arange(d_tau["episodes"]), rep["split_fractions"], cfg["seed"])
    assert [p.tolist() for p in again] == [eps[s] for s in ("train", "calibration", "test")]
    for s, e in splits.items():
        assert e["episodes"] == len(eps[s]) and e["rows"] == e["observations"] * d_tau["seeds"]
    assert sum(e["rows"] for e in splits.values()) == d_tau["rows"] and splits["calibration"]["rows"] == n_cal
    # Split conformal: the offset is the ⌈(n+1)(1−α)⌉-th smallest calibration conformity score,
    # so (continuous scores, no ties) exactly that many calibration rows are covered.
    rank = math.ceil((n_cal + 1) * (1 - Fraction(str(alpha))))
    assert rank == 10639 and splits["calibration"]["covered_rows"] == rank
    # Coverage and its Wilson interval from the counts; per-episode figures consistent.
    for e in splits.values():
        assert e["coverage"] == pytest.approx(e["covered_rows"] / e["rows"])
        assert e["coverage_wilson95"] == pytest.approx(_wilson(e["covered_rows"], e["rows"]))
        assert e["episodes_at_target_wilson95"] == pytest.approx(_wilson(e["episodes_at_target"], e["episodes"]))
        assert e["episode_coverage_min"] <= e["episode_coverage_mean"] <= 1
    # The nominal coverage holds on the held-out test episodes (the README's claim).
    assert splits["test"]["coverage"] >= 1 - alpha
    if cfg["variant"] != "piw":
        # The bound is f_τ(x) + q: on every split mean bound − mean raw quantile is the offset.
        for e in splits.values():
            assert e["mean_bound"] - e["mean_raw_quantile"] == pytest.approx(offset, rel=1e-9)
            assert offset > 0 and e["raw_coverage"] <= e["coverage"]  # here q > 0: it only adds coverage
    # The README's table and prose quote these figures.
    test = splits["test"]
    quoted = f"{test['coverage']:.3f} [{test['coverage_wilson95'][0]:.3f}, {test['coverage_wilson95'][1]:.3f}]"
    if name == "cqr":
        assert f"q = {offset:.4g} (n = 11 820" in README
        assert f"**{test['coverage']:.3f}** | **[{test['coverage_wilson95'][0]:.3f}, " \
               f"{test['coverage_wilson95'][1]:.3f}]**" in README
    else:
        assert f"| {offset:.{4 if name == 'cqr-cos' else 3}g} | {quoted} |" in README  # as the README rounds q


def test_smd_threshold_is_the_quantile_it_reports():
    smd, rep = _json("smd/smd.json"), _json("smd/report.json")
    info, cal = smd["threshold_info"], rep["distances"]["calibration (calibration-set episodes)"]
    # t_s is the γ = 0.99 quantile of the 3 002 calibration states' distances (as summarised).
    assert (info["method"], info["gamma"], info["unit"]) == ("quantile", 0.99, "state")
    assert smd["threshold"] == cal["q99"] == rep["threshold"] and cal["n"] == info["n_calibration_states"] == 3002
    assert cal["median"] < cal["q99"] <= cal["max"]
    # Episodes it would halt: the shares are the counts over the episodes.
    for v in rep["would_halt"].values():
        assert v["share"] == pytest.approx(v["would_halt"] / v["episodes"])
    assert rep["would_halt"]["calibration-set episodes"]["episodes"] == info["n_calibration_episodes"]
    # The stored model: Σ + λI = LLᵀ positive definite, of the n_fit expert states reported.
    model = SMD.load(SIM / "smd")
    assert model.threshold == smd["threshold"] and model.n_fit == rep["distances"]["fit (expert)"]["n"]
    assert np.linalg.eigvalsh(model.chol @ model.chol.T).min() > 0
    # smd-youden/ is fitted on the same expert states: the same μ and Σ, only the threshold differs.
    youden = SMD.load(SIM / "smd-youden")
    np.testing.assert_array_equal(youden.mean, model.mean)
    np.testing.assert_array_equal(youden.chol, model.chol)
    assert f"t_s = {smd['threshold']:.3f}" in README
    assert "halt 1 of the 40 calibration episodes and 103 of the 579" in README


def test_youden_choice_follows_from_its_stored_curve():
    smd, rep = _json("smd-youden/smd.json"), _json("smd-youden/report.json")
    info, curve, dist = smd["threshold_info"], rep["youden_curve"], rep["distances"]
    taus, thr = np.array(curve["taus"]), np.array(curve["thresholds"])
    tpr, fpr, j = (np.array(curve[k]) for k in ("tpr", "fpr", "j"))
    n_fail = info["campaign_failed"]
    n_ok = info["campaign_episodes"] - n_fail
    assert np.allclose(taus, np.arange(101) * 0.005 + 0.5)  # the default grid 0.5 … 1.0
    # The thresholds are quantiles of the campaign's state distances: τ = 0.5, 0.99, 1 give
    # the summary's median, q99 and max; rising thresholds flag fewer episodes.
    alld = dist["campaign (all)"]
    assert alld["n"] == info["n_calibration_states"] == dist["campaign failures"]["n"] + dist["campaign successes"]["n"]
    assert thr[0] == pytest.approx(alld["median"]) and thr[-1] == pytest.approx(alld["max"])
    assert thr[np.isclose(taus, 0.99)][0] == pytest.approx(alld["q99"])
    assert np.all(np.diff(thr) >= 0) and np.all(np.diff(tpr) <= 0) and np.all(np.diff(fpr) <= 0)
    # TPR, FPR are shares of 6 failed and 26 successful episodes; J = TPR − α·FPR.
    assert np.allclose(tpr * n_fail, np.round(tpr * n_fail)) and np.allclose(fpr * n_ok, np.round(fpr * n_ok))
    assert np.allclose(j, tpr - info["youden_alpha"] * fpr)
    # The choice: the largest τ among those maximising J (ties → the higher threshold).
    best = max(i for i in range(taus.size) if np.isclose(j[i], j.max()))
    assert info["tau"] == pytest.approx(taus[best]) and info["t_s"] == smd["threshold"] == thr[best]
    assert (info["J"], info["tpr"], info["fpr"]) == pytest.approx((j[best], tpr[best], fpr[best]))
    halt = rep["would_halt"]
    assert halt["campaign failures"]["would_halt"] == round(tpr[best] * n_fail) == 5
    assert halt["campaign successes"]["would_halt"] == round(fpr[best] * n_ok) == 0
    assert f"τ = {info['tau']:.2f}, **t_s = {info['t_s']:.3f}**, J = {info['J']:.3f} " \
           f"(TPR {info['tpr']:.3f}, FPR {info['fpr']:.3f})" in README
