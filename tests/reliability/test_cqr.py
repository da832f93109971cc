"""CQR: coverage on data with known quantiles, the conformal rank, variants, bad input,
persistence and determinism."""

import json
import math

import numpy as np
import pytest
import torch

from reconvla_ur5.reliability import CQR, conformal_rank, features, variant_target
from reconvla_ur5.reliability.synthetic import heteroscedastic_data, true_quantile

SMALL = dict(hidden=(32,), max_epochs=15)


def _fit_small(seed=0, n=3000, width=8, **kw):
    rng = np.random.default_rng(seed)
    x, d = heteroscedastic_data(n, width, rng)
    return CQR(seed=seed, **{**SMALL, **kw}).fit(x, d), rng


@pytest.mark.parametrize("alpha", [0.1, 0.2])
def test_coverage_over_seeds_matches_target(alpha):
    covs = []
    for seed in range(10):
        cqr, rng = _fit_small(seed, n=4000)
        x_cal, d_cal = heteroscedastic_data(2000, 8, rng)
        x_te, d_te = heteroscedastic_data(20000, 8, rng)
        cqr.calibrate(x_cal, d_cal, alpha=alpha)
        covs.append(np.mean(d_te <= cqr.score(x_te)))
    covs = np.array(covs)
    assert abs(covs.mean() - (1 - alpha)) < 0.015, covs
    assert covs.min() > 1 - alpha - 0.05, covs


def test_quantile_model_learns_the_known_quantile_and_adapts_to_scale():
    cqr, rng = _fit_small(0, n=8000)
    x_cal, d_cal = heteroscedastic_data(3000, 8, rng)
    x_te, d_te = heteroscedastic_data(20000, 8, rng)
    cqr.calibrate(x_cal, d_cal)
    truth = true_quantile(x_te, 0.9)
    raw = cqr.predict_raw(x_te)
    assert np.mean(np.abs(raw - truth)) < 0.15 * truth.mean()
    # Heteroscedastic data: a constant bound would under-cover the noisy third and
    # over-cover the calm third; the conditional model keeps both near the target.
    order = np.argsort(x_te[:, 0])
    covered = d_te <= cqr.score(x_te)
    low, high = covered[order[:6000]].mean(), covered[order[-6000:]].mean()
    assert abs(low - 0.9) < 0.05 and abs(high - 0.9) < 0.05, (low, high)


def test_offset_is_the_finite_sample_rank_of_residuals():
    cqr, rng = _fit_small(1, n=500)
    x_cal = rng.standard_normal((19, 8)).astype(np.float32)
    residuals = rng.permutation(np.arange(1.0, 20.0)) * 0.01  # 0.01 … 0.19, shuffled
    d_cal = cqr.predict_raw(x_cal) + residuals
    cqr.calibrate(x_cal, d_cal, alpha=0.1)  # rank ceil(20 * 0.9) = 18
    assert cqr.offset == pytest.approx(0.18, abs=1e-9)
    cqr.calibrate(x_cal, d_cal, alpha=0.2)  # rank ceil(20 * 0.8) = 16
    assert cqr.offset == pytest.approx(0.16, abs=1e-9)
    np.testing.assert_allclose(cqr.score(x_cal), cqr.predict_raw(x_cal) + 0.16, atol=1e-12)
    assert cqr.n_cal == 19


def test_conformal_rank_edges():
    assert conformal_rank(9, 0.1) == 9
    assert conformal_rank(10, 0.2) == 9
    assert conformal_rank(9, 0.7) == 3  # float gives 10 * 0.3 = 3.0000000000000004
    with pytest.raises(ValueError, match="too few calibration points for alpha=0.1.*need n >= 9"):
        conformal_rank(8, 0.1)


def test_too_few_calibration_points_raise():
    cqr, rng = _fit_small(0, n=500)
    x, d = heteroscedastic_data(8, 8, rng)
    with pytest.raises(ValueError, match="too few calibration points"):
        cqr.calibrate(x, d, alpha=0.1)
    assert cqr.offset is None


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_rows_are_rejected_naming_rows(bad):
    rng = np.random.default_rng(0)
    x, d = heteroscedastic_data(300, 8, rng)
    x[[3, 17], 2] = bad
    with pytest.raises(ValueError, match=r"X_train has NaN or infinite values in rows \[3, 17\]"):
        CQR(**SMALL).fit(x, d)
    x, d = heteroscedastic_data(300, 8, rng)
    d[5] = bad
    with pytest.raises(ValueError, match=r"d_train has NaN or infinite values at indices \[5\]"):
        CQR(**SMALL).fit(x, d)


def test_score_nonfinite_modes():
    cqr, rng = _fit_small(0, n=500)
    x, d = heteroscedastic_data(30, 8, rng)
    cqr.calibrate(x, d)
    bad = x.copy()
    bad[2, 0] = np.nan
    bad[4, 1] = np.inf
    with pytest.raises(ValueError, match=r"rows \[2, 4\]"):
        cqr.score(bad)
    s = cqr.score(bad, nonfinite="nan")
    assert np.isnan(s[[2, 4]]).all() and np.isfinite(np.delete(s, [2, 4])).all()
    np.testing.assert_array_equal(np.delete(s, [2, 4]), np.delete(cqr.score(x), [2, 4]))


def test_wrong_shapes_are_rejected():
    cqr, rng = _fit_small(0, n=500)
    x, d = heteroscedastic_data(50, 8, rng)
    with pytest.raises(ValueError, match="2-D array"):
        CQR(**SMALL).fit(x[:, 0], d)
    with pytest.raises(ValueError, match="d_train has 49 entries; expected 50"):
        CQR(**SMALL).fit(x, d[:-1])
    with pytest.raises(ValueError, match="X has 7 features per row but this CQR expects 8"):
        cqr.predict_raw(x[:, :7])
    with pytest.raises(ValueError, match="X_cal has 9 features per row; expected 8"):
        cqr.calibrate(np.hstack([x, x[:, :1]]), d)
    with pytest.raises(RuntimeError, match="not calibrated"):
        cqr.score(x)
    with pytest.raises(RuntimeError, match="not fitted"):
        CQR().predict_raw(x)
    with pytest.raises(ValueError, match="score_tau=0.5 is not one of taus"):
        CQR(taus=(0.9,), score_tau=0.5)
    with pytest.raises(ValueError, match="variant must be one of dis, cos, piw"):
        CQR(variant="width")


def test_save_load_round_trip_and_width_check(tmp_path):
    cqr, rng = _fit_small(3, n=800, taus=(0.5, 0.9))
    x, d = heteroscedastic_data(200, 8, rng)
    cqr.calibrate(x, d)
    cqr.save(tmp_path / "m")
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["cqr.json", "cqr.safetensors"]
    cfg = json.loads((tmp_path / "m" / "cqr.json").read_text())
    assert cfg["feature_width"] == 8 and cfg["taus"] == [0.5, 0.9] and cfg["score_tau"] == 0.9
    loaded = CQR.load(tmp_path / "m")
    np.testing.assert_array_equal(loaded.score(x), cqr.score(x))
    np.testing.assert_array_equal(loaded.predict_quantiles(x), cqr.predict_quantiles(x))
    assert loaded.offset == cqr.offset and loaded.variant == "dis"
    with pytest.raises(ValueError, match=r"X has 1031 features per row but the CQR model "
                                         r"loaded from .*m expects 8"):
        loaded.score(np.zeros((10, 1031), np.float32))


def test_load_rejects_malformed_artifacts(tmp_path):
    cqr, _ = _fit_small(0, n=300)
    cqr.save(tmp_path / "m")
    with pytest.raises(ValueError, match="cqr.json: missing"):
        CQR.load(tmp_path / "nowhere")
    cfg_path = tmp_path / "m" / "cqr.json"
    cfg = json.loads(cfg_path.read_text())
    cfg_path.write_text(json.dumps({**cfg, "feature_width": 9}))
    with pytest.raises(ValueError, match=r"tensor 'x_mean' has shape \(8,\); expected \(9,\)"):
        CQR.load(tmp_path / "m")
    cfg_path.write_text(json.dumps({**cfg, "kind": "SMD"}))
    with pytest.raises(ValueError, match="field 'kind' must be 'CQR'"):
        CQR.load(tmp_path / "m")


def test_fit_is_deterministic_for_a_seed():
    rng = np.random.default_rng(7)
    x, d = heteroscedastic_data(1500, 8, rng)
    a = CQR(seed=5, **SMALL).fit(x, d).predict_raw(x)
    b = CQR(seed=5, **SMALL).fit(x, d).predict_raw(x)
    torch.set_num_threads(1)
    c = CQR(seed=6, num_threads=2, **SMALL).fit(x, d).predict_raw(x)
    assert torch.get_num_threads() == 1  # fit restores the caller's thread count
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_early_stopping_holds_out_whole_episodes():
    rng = np.random.default_rng(0)
    x, d = heteroscedastic_data(2000, 8, rng)
    groups = np.repeat(np.arange(40), 50)
    cqr = CQR(seed=0, val_fraction=0.1, **SMALL).fit(x, d, groups=groups)
    assert cqr.history["val_rows"] == 4 * 50 and cqr.history["train_rows"] == 36 * 50
    with pytest.raises(ValueError, match=r"groups must hold one episode id per row of X_train"):
        CQR(**SMALL).fit(x, d, groups=groups[:-1])
    cqr = CQR(seed=0, hidden=(32,), max_epochs=200, patience=2).fit(x, d)
    assert cqr.history["epochs_run"] < 200  # stopped early
    assert cqr.history["best_epoch"] == cqr.history["epochs_run"] - 2


def test_variant_targets_by_hand():
    a_hat = np.array([[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                      [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    a_gt = np.array([[0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
                     [0.0, 0.0, 0.3, 0.0, 0.4, 0.0, 1.0]])
    np.testing.assert_allclose(variant_target("dis", a_hat, a_gt), [0.2, 0.5])
    np.testing.assert_allclose(variant_target("dis", a_hat, a_gt, dims=7),
                               [math.sqrt(0.04 + 1), math.sqrt(0.25 + 1)])
    np.testing.assert_allclose(variant_target("cos", a_hat, a_gt),
                               [1 - 0.01 / (0.1 * math.sqrt(0.05)), 1.0])
    np.testing.assert_allclose(variant_target("piw", a_hat, a_gt, dims=[0, 1, 2]),
                               [[0.0, 0.2, 0.0], [0.0, 0.0, 0.3]])
    with pytest.raises(ValueError, match="a_hat has 6 features per row; expected 7"):
        variant_target("dis", a_hat[:, :6], a_gt)
    with pytest.raises(ValueError, match="dims must select"):
        variant_target("dis", a_hat, a_gt, dims=[0, 7])


def test_features_concatenates_latent_and_action():
    z = np.arange(10 * 4, dtype=np.float64).reshape(10, 4)
    a = np.ones((10, 7))
    x = features(z, a)
    assert x.shape == (10, 11) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:, :4], z)
    with pytest.raises(ValueError, match="leading shape"):
        features(z[:9], a)


def _action_data(n, rng, width=8):
    """Actions whose per-dimension expert residual has a scale set by feature 0."""
    x = rng.standard_normal((n, width)).astype(np.float32)
    a_hat = rng.normal(0, 0.05, (n, 7))
    scale = 0.01 + 0.02 * np.exp(0.5 * x[:, :1])
    a_gt = a_hat + scale * rng.standard_normal((n, 7))
    return x, a_hat, a_gt


def test_piw_variant_box_coverage_and_score():
    rng = np.random.default_rng(0)
    x, a_hat, a_gt = _action_data(6000, rng)
    cqr = CQR(variant="piw", alpha=0.2, seed=0, **SMALL)
    assert cqr.taus == (0.1, 0.9)
    cqr.fit(x, cqr.target(a_hat, a_gt))
    x_c, ah_c, ag_c = _action_data(2000, rng)
    cqr.calibrate(x_c, cqr.target(ah_c, ag_c))
    x_t, ah_t, ag_t = _action_data(20000, rng)
    cov = cqr.covers(x_t, cqr.target(ah_t, ag_t)).mean()
    assert abs(cov - 0.8) < 0.02
    q = cqr.predict_quantiles(x_t[:5])
    assert q.shape == (5, 2, 6) and (q[:, 0] < q[:, 1]).all()
    expect = np.maximum(np.linalg.norm(q[:, 0] - cqr.offset, axis=1),
                        np.linalg.norm(q[:, 1] + cqr.offset, axis=1))
    np.testing.assert_allclose(cqr.score(x_t[:5]), expect, rtol=1e-12)
    # A wider predicted interval means a larger score: it tracks the noise scale.
    assert np.corrcoef(cqr.score(x_t), x_t[:, 0])[0, 1] > 0.8


def test_cos_variant_calibrates_an_upper_bound():
    rng = np.random.default_rng(1)
    x, a_hat, a_gt = _action_data(4000, rng)
    cqr = CQR(variant="cos", seed=0, **SMALL)
    cqr.fit(x, cqr.target(a_hat, a_gt))
    x_c, ah_c, ag_c = _action_data(2000, rng)
    cqr.calibrate(x_c, cqr.target(ah_c, ag_c))
    x_t, ah_t, ag_t = _action_data(10000, rng)
    target = variant_target("cos", ah_t, ag_t)
    assert abs(np.mean(target <= cqr.score(x_t)) - 0.9) < 0.025
    assert np.array_equal(cqr.covers(x_t, target), target <= cqr.score(x_t))
