"""SMD against scipy, singular covariances, persistence, and both threshold rules."""

import json

import numpy as np
import pytest
from scipy.spatial.distance import mahalanobis

from reconvla_ur5.reliability import SMD, smd_threshold_quantile, youden_threshold


def _states(n=500, d=8, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((d, d))
    return rng.multivariate_normal(rng.standard_normal(d), a @ a.T + 0.1 * np.eye(d), size=n)


def test_distances_agree_with_scipy_mahalanobis():
    s = _states()
    smd = SMD.fit(s, ridge=0.0)
    mu = s.mean(axis=0)
    vi = np.linalg.inv(np.cov(s, rowvar=False, ddof=1))  # reference only
    probe = _states(50, seed=1)
    expect = [mahalanobis(p, mu, vi) for p in probe]
    np.testing.assert_allclose(smd.score(probe), expect, rtol=1e-9)
    assert smd.distance(probe[3]) == pytest.approx(expect[3], rel=1e-9)


def test_ridge_is_added_to_the_unbiased_covariance():
    s = _states(40, d=3)
    smd = SMD.fit(s, ridge=0.5)
    np.testing.assert_allclose(smd.chol @ smd.chol.T,
                               np.cov(s, rowvar=False, ddof=1) + 0.5 * np.eye(3), rtol=1e-12)


def test_singular_covariance_without_ridge_is_a_clear_error():
    s = _states(200, d=4)
    s[:, 3] = 2 * s[:, 0] - s[:, 1]  # collinear component
    with pytest.raises(ValueError, match="covariance of the 200 expert states .* is singular"
                                         ".*ridge > 0"):
        SMD.fit(s, ridge=0.0)
    const = _states(200, d=4)
    const[:, 2] = 0.3  # e.g. a gripper that never moved
    with pytest.raises(ValueError, match="singular"):
        SMD.fit(const, ridge=0.0)
    assert np.isfinite(SMD.fit(const, ridge=1e-6).score(const)).all()
    with pytest.raises(ValueError, match="singular"):
        SMD.fit(_states(5, d=8), ridge=0.0)  # fewer states than dimensions


def test_bad_states_are_rejected():
    smd = SMD.fit(_states())
    with pytest.raises(ValueError, match=r"states must have shape \(n, 8\)"):
        smd.score(np.zeros((3, 7)))
    with pytest.raises(ValueError, match=r"state must have shape \(8,\)"):
        smd.distance(np.zeros(9))
    bad = _states(5)
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"NaN or infinite values in rows \[1\]"):
        smd.score(bad)
    with pytest.raises(ValueError, match="NaN or infinite"):
        smd.distance(np.full(8, np.inf))
    with pytest.raises(ValueError, match="at least 2 rows"):
        SMD.fit(_states(1))
    with pytest.raises(ValueError, match="ridge must be"):
        SMD.fit(_states(), ridge=-1.0)


def test_save_load_round_trip(tmp_path):
    s = _states()
    smd = SMD.fit(s)
    smd.threshold = smd_threshold_quantile(smd.score(s), 0.99)
    smd.threshold_info = {"method": "quantile", "gamma": 0.99}
    smd.save(tmp_path / "cal")
    back = SMD.load(tmp_path / "cal")
    np.testing.assert_array_equal(back.score(s), smd.score(s))
    assert back.threshold == smd.threshold and back.threshold_info["gamma"] == 0.99
    np.testing.assert_array_equal(back.flag(s), smd.flag(s))
    assert back.flag(s).mean() == pytest.approx(0.01, abs=0.005)
    cfg_path = tmp_path / "cal" / "smd.json"
    cfg = json.loads(cfg_path.read_text())
    cfg_path.write_text(json.dumps({**cfg, "width": 7}))
    with pytest.raises(ValueError, match=r"tensor 'mean' has shape \(8,\); expected \(7,\)"):
        SMD.load(tmp_path / "cal")


def test_quantile_threshold():
    d = np.arange(1.0, 101.0)
    assert smd_threshold_quantile(d, 0.99) == pytest.approx(np.quantile(d, 0.99))
    assert smd_threshold_quantile(d, 1.0) == 100.0
    with pytest.raises(ValueError, match="gamma must lie in"):
        smd_threshold_quantile(d, 1.5)


def test_youden_sweep_finds_the_known_optimum():
    # Calibration distances 0..100: the τ-quantile is exactly 100·τ.
    calib = np.arange(0.0, 101.0)
    # Successes peak at ≤ 60 except one at 85; failures peak at 70, 80, 90, 95.
    emax = np.array([10, 20, 30, 40, 50, 60, 85, 70, 80, 90, 95], dtype=float)
    failed = np.array([0] * 7 + [1] * 4, dtype=bool)
    taus = np.round(np.arange(0.50, 1.0001, 0.01), 2)
    tau, thr, curve = youden_threshold(emax, failed, calib, taus, alpha=2.0)
    # J(t) = TPR − 2·FPR. t in [60, 70) flags every failure and one success: 1 − 2/7 ≈ 0.71;
    # [50, 60): 1 − 4/7; [70, 80): 3/4 − 2/7; [85, 90): 2/4 − 0. Optimum t in [60, 70), i.e.
    # τ in 0.60 … 0.69 (t = 60 flags nothing at 60: strictly greater); ties → larger τ.
    assert tau == 0.69 and thr == pytest.approx(69.0)
    i = int(np.flatnonzero(curve.taus == 0.65)[0])
    assert curve.tpr[i] == 1.0 and curve.fpr[i] == pytest.approx(1 / 7)
    assert curve.j.max() == pytest.approx(1 - 2 / 7) == curve.j[i]
    assert curve.j[int(np.flatnonzero(curve.taus == 0.59)[0])] == pytest.approx(1 - 4 / 7)
    np.testing.assert_allclose(curve.thresholds, 100 * taus)
    # When a false halt costs 10 missed failures, only thresholds above every success pay:
    # t in [85, 90) gives J = 1/2, the best → τ = 0.89.
    tau10, thr10, _ = youden_threshold(emax, failed, calib, taus, alpha=10.0)
    assert tau10 == 0.89 and thr10 == pytest.approx(89.0)


def test_youden_needs_both_outcomes():
    with pytest.raises(ValueError, match="both failed and successful"):
        youden_threshold([1.0, 2.0], [True, True], np.arange(10.0))
    with pytest.raises(ValueError, match="failed has 1 entries; expected 2"):
        youden_threshold([1.0, 2.0], [True], np.arange(10.0))


@pytest.mark.parametrize("mean, chol, match", [
    ([np.nan, 0.0], np.eye(2), r"^SMD mean has NaN or infinite values"),
    ([0.0, 0.0], [[1.0, 0.0], [np.inf, 1.0]], r"^SMD chol has NaN or infinite values"),
    ([0.0, 0.0], np.eye(3), r"^SMD chol has 3 features per row; expected 2$"),
    ([0.0, 0.0], np.eye(3)[:, :2], r"^SMD chol must be \(2, 2\); got \(3, 2\)$"),
])
def test_a_model_with_non_finite_or_misshapen_parameters_is_refused(mean, chol, match):
    # NaN parameters would give NaN distances, which never exceed a threshold: no halt, ever.
    with pytest.raises(ValueError, match=match):
        SMD(np.asarray(mean), np.asarray(chol), ridge=0.0, n_fit=10)
