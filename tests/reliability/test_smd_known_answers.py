"""SMD against independent references and hand-worked answers: scipy / the chi distribution,
1-D models whose distances are known by hand, the singularity rule at its boundary, every
artifact field at load, and both threshold rules on tiny curves worked out by hand."""

import json
import re
import warnings

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file
from scipy import stats
from scipy.spatial.distance import mahalanobis

from reconvla_ur5.reliability import SMD, smd_threshold_quantile, youden_threshold

EPS = np.finfo(np.float64).eps
LINE = np.array([[-1.0], [0.0], [1.0]])  # mean 0, unbiased variance 1: D(x) = |x|


# -- distances ----------------------------------------------------------------------------

def test_distances_of_gaussian_states_follow_chi_with_8_dof():
    rng = np.random.default_rng(7)
    a = rng.standard_normal((8, 8))
    mu, cov = rng.standard_normal(8), a @ a.T + 0.5 * np.eye(8)
    smd = SMD.fit(rng.multivariate_normal(mu, cov, size=40_000), ridge=0.0)
    d = smd.score(rng.multivariate_normal(mu, cov, size=40_000))
    # D² of a Gaussian state is chi²(8) (parameters estimated from 40k states: ~1 % off).
    levels = [0.1, 0.5, 0.9, 0.99]
    np.testing.assert_allclose(np.quantile(d, levels), stats.chi(8).ppf(levels), rtol=0.03)
    np.testing.assert_allclose(np.quantile(d ** 2, levels), stats.chi2(8).ppf(levels), rtol=0.06)


def test_a_model_with_known_parameters_matches_scipy_exactly():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((8, 8))
    mu, cov = rng.standard_normal(8), a @ a.T + 0.1 * np.eye(8)
    smd = SMD(mu, np.linalg.cholesky(cov), 0.0, 100)
    probe = rng.standard_normal((20, 8)) * 3
    vi = np.linalg.inv(cov)
    expect = [mahalanobis(p, mu, vi) for p in probe]
    np.testing.assert_allclose(smd.score(probe), expect, rtol=1e-9)
    np.testing.assert_allclose([smd.distance(p) for p in probe], expect, rtol=1e-9)


def test_distances_match_scipys_triangular_solve_on_ill_conditioned_factors():
    """The forward substitution against LAPACK's (scipy.linalg.solve_triangular) where the
    scales of the components differ by up to 1e6, as position, quaternion and grip can."""
    from scipy.linalg import solve_triangular

    rng = np.random.default_rng(5)
    for width in (1, 3, 8):
        a = rng.standard_normal((width, width)) * 10 ** rng.uniform(-5, 1, width)
        smd = SMD(rng.standard_normal(width), np.linalg.cholesky(a @ a.T + 1e-10 * np.eye(width)), 1e-10, 50)
        probe = smd.mean + rng.standard_normal((200, width)) @ smd.chol.T * 3
        y = solve_triangular(smd.chol, (probe - smd.mean).T, lower=True)
        expect = np.sqrt(np.sum(y * y, axis=0))
        # Both solves are backward stable: they differ by rounding, up to cond(L)·ε ≈ 1e-10 here.
        np.testing.assert_allclose(smd.score(probe), expect, rtol=1e-10)
        np.testing.assert_allclose([smd.distance(p) for p in probe[:20]], expect[:20], rtol=1e-10)


def test_hand_worked_1d_models():
    smd = SMD.fit(LINE, ridge=0.0)
    np.testing.assert_allclose(smd.score([[2.0], [-3.0], [0.0]]), [2.0, 3.0, 0.0], rtol=1e-12)
    # Two states are enough: 0 and 2 → mean 1, unbiased variance 2.
    two = SMD.fit([[0.0], [2.0]], ridge=0.0)
    assert two.n_fit == 2 and two.distance([3.0]) == pytest.approx(np.sqrt(2), rel=1e-12)
    # ridge adds to the variance: 1 + 0.5 → D(3) = 3 / sqrt(1.5).
    assert SMD.fit(LINE, ridge=0.5).distance([3.0]) == pytest.approx(3 / np.sqrt(1.5), rel=1e-12)
    # The default ridge is 1e-6.
    default = SMD.fit(LINE)
    assert default.ridge == 1e-6
    assert default.distance([3.0]) == pytest.approx(3 / np.sqrt(1 + 1e-6), rel=1e-12)


def test_flag_is_strictly_above_the_threshold():
    smd = SMD.fit(LINE, ridge=0.0)
    smd.threshold = 2.0
    np.testing.assert_array_equal(smd.flag([[2.0], [-2.0], [2.5], [-3.0], [0.1]]),
                                  [False, False, True, True, False])
    with pytest.raises(RuntimeError, match="no threshold"):
        SMD.fit(LINE).flag(LINE)


def test_constructor_takes_plain_numbers():
    # Identity covariance: D([3, 4]) = 5; a threshold passed to the constructor is used.
    info = {"method": "manual"}
    smd = SMD([0, 0], [[1, 0], [0, 1]], 0, 2, threshold=5, threshold_info=info)
    assert smd.mean.dtype == smd.chol.dtype == np.float64
    assert smd.distance([3, 4]) == 5.0 and smd.threshold == 5.0
    np.testing.assert_array_equal(smd.flag([[3, 4], [6, 8]]), [False, True])
    assert smd.threshold_info == info


def test_distances_are_scale_invariant():
    # Metres or nanometres: the same distances (the singularity test is relative).
    rng = np.random.default_rng(1)
    s, probe = rng.standard_normal((300, 8)), rng.standard_normal((10, 8))
    np.testing.assert_allclose(SMD.fit(s * 1e-10, ridge=0.0).score(probe * 1e-10),
                               SMD.fit(s, ridge=0.0).score(probe), rtol=1e-9)


def test_fit_and_load_raise_no_warnings(tmp_path):
    # Not even a DeprecationWarning: one per fit would flood a calibration log.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        smd = SMD.fit(np.random.default_rng(0).standard_normal((50, 4)))
        SMD.load(smd.save(tmp_path / "cal")).score(np.zeros((1, 4)))


@pytest.mark.parametrize("states", [np.full((10, 3), 0.7), np.full((10, 1), 0.7)])
def test_constant_states_are_singular(states):
    with pytest.raises(ValueError, match="covariance of the 10 expert states .* is singular"):
        SMD.fit(states, ridge=0.0)


@pytest.mark.parametrize("ridge", [-1.0, np.nan, np.inf])
def test_bad_ridge(ridge):
    with pytest.raises(ValueError, match="ridge must be a finite number >= 0"):
        SMD.fit(LINE, ridge=ridge)


def test_input_errors_name_the_argument_and_the_model():
    smd = SMD.fit(LINE)
    with pytest.raises(ValueError, match="expert states S needs at least 2 rows"):
        SMD.fit([[1.0]])
    with pytest.raises(ValueError, match=r"states has NaN or infinite values in rows \[1\]"):
        smd.score([[0.0], [np.nan]])
    with pytest.raises(ValueError, match="for this SMD"):
        smd.score(np.zeros((2, 3)))
    # Non-numeric states are a ValueError on both paths.
    for call in (lambda: smd.score([["a"]]), lambda: smd.distance(["a"])):
        with pytest.raises(ValueError):
            call()


# -- persistence --------------------------------------------------------------------------

def _saved(tmp_path, threshold=0.5, info=None):
    smd = SMD.fit([[0.0], [2.0]], ridge=0.0)  # width 1, n_fit 2, ridge 0: the smallest valid
    smd.threshold, smd.threshold_info = threshold, info or {}
    return smd.save(tmp_path / "cal")


def test_round_trip_of_the_smallest_model(tmp_path):
    back = SMD.load(_saved(tmp_path, 0.5, {"method": "quantile", "gamma": 0.9}))
    assert (back.width, back.n_fit, back.ridge, back.threshold) == (1, 2, 0.0, 0.5)
    assert back.threshold_info == {"method": "quantile", "gamma": 0.9}
    assert back.distance([3.0]) == pytest.approx(np.sqrt(2), rel=1e-12)
    assert SMD.load(_saved(tmp_path, None)).threshold is None
    with pytest.raises(ValueError, match=re.escape(f"for the SMD loaded from {tmp_path / 'cal'}")):
        back.score(np.zeros((2, 2)))


@pytest.mark.parametrize("field, value", [
    ("width", 0), ("width", 1.5), ("ridge", -1.0), ("ridge", "x"), ("ridge", float("nan")),
    ("n_fit", 1), ("n_fit", 2.5), ("threshold", 0.0), ("threshold", -1.0), ("threshold", True),
    ("threshold", "x"), ("threshold", float("nan")), ("threshold_info", [1])])
def test_bad_json_fields_are_named_with_the_file(tmp_path, field, value):
    folder = _saved(tmp_path)
    path = folder / "smd.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), field: value}))
    with pytest.raises(ValueError, match=re.escape(f"{path}: field '{field}'")):
        SMD.load(folder)


def _with_chol(tmp_path, chol):
    d = len(chol)
    smd = SMD(np.zeros(d), np.eye(d), 0.0, 10)
    folder = smd.save(tmp_path / "cal")
    arrays = load_file(folder / "smd.safetensors")
    save_file({**arrays, "chol": np.asarray(chol, dtype=np.float64)}, folder / "smd.safetensors")
    return folder


@pytest.mark.filterwarnings("ignore:overflow encountered")
@pytest.mark.parametrize("chol, message", [
    ([[1.0, 0.5], [0.0, 1.0]], "not a lower-triangular Cholesky factor"),  # upper entry
    ([[1.0, 0.0], [0.5, -1.0]], "positive diagonal"),
    ([[1.0, 0.0], [0.5, 0.0]], "positive diagonal"),  # zero diagonal: malformed, not just singular
    (np.diag([1.0, 1e200]), "covariance that is not finite"),  # L Lᵀ overflows
    # Singular when λ_min ≤ d·ε·λ_max: eigenvalues (1, 1, 1, 2ε) with d = 4 ...
    (np.diag([1.0, 1.0, 1.0, np.sqrt(2 * EPS)]), "covariance that is singular"),
    # ... and (1e-12, 1, 1, 1e6): 1e-12 ≤ 4ε·1e6 (compared with the largest, not the second).
    (np.diag([1e-6, 1.0, 1.0, 1e3]), "covariance that is singular"),
])
def test_bad_cholesky_factor_is_named_with_the_file(tmp_path, chol, message):
    folder = _with_chol(tmp_path, chol)
    with pytest.raises(ValueError, match=re.escape(f"{folder / 'smd.safetensors'}: tensor 'chol'")
                       + f".*{message}"):
        SMD.load(folder)


def test_just_regular_factor_loads(tmp_path):
    # Eigenvalues (1, 1, 1, 8ε): above 4ε, so not singular.
    smd = SMD.load(_with_chol(tmp_path, np.diag([1.0, 1.0, 1.0, np.sqrt(8 * EPS)])))
    assert smd.distance([2.0, 0, 0, 0]) == pytest.approx(2.0)


@pytest.mark.parametrize("tensor, shape", [("mean", (2,)), ("chol", (1, 2))])
def test_tensor_of_the_wrong_shape_is_named_with_the_file(tmp_path, tensor, shape):
    folder = _saved(tmp_path)
    st = folder / "smd.safetensors"
    save_file({**load_file(st), tensor: np.ones(shape)}, st)
    with pytest.raises(ValueError, match=re.escape(f"{st}: tensor '{tensor}' has shape {shape}")):
        SMD.load(folder)


# -- thresholds ---------------------------------------------------------------------------

def test_quantile_threshold_known_answers():
    d = np.array([5.0, 1.0, 4.0, 2.0, 3.0])
    # Linear interpolation: γ = 0.99 sits at rank 0.99·4 = 3.96 between 4 and 5 → 4.96 (default γ).
    assert smd_threshold_quantile(d) == pytest.approx(4.96)
    assert smd_threshold_quantile(d, 0.99) == pytest.approx(np.quantile(d, 0.99, method="linear"))
    assert smd_threshold_quantile(d, 0.5) == 3.0 and smd_threshold_quantile(d, 1.0) == 5.0
    with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\]"):
        smd_threshold_quantile(d, 0.0)
    with pytest.raises(ValueError, match="calib_distances has NaN"):
        smd_threshold_quantile([1.0, np.nan])


# Calibration distances 0..100: the τ-quantile is 100·τ. Ten successes peak at ≤ 80 except one
# at 85; four failures peak at 82, 90, 95, 97.
CALIB = np.arange(0.0, 101.0)
EMAX = np.array([5, 10, 20, 30, 40, 50, 60, 70, 80, 85, 82, 90, 95, 97], dtype=float)
FAILED = np.array([0] * 10 + [1] * 4, dtype=bool)
TAUS = np.round(np.arange(0.50, 1.0001, 0.01), 2)


@pytest.mark.parametrize("alpha, tau", [
    # t in [80, 82): TPR 1, FPR 1/10 → J = 1 − α/10; t in [85, 90): TPR 3/4, FPR 0 → J = 3/4.
    (2.0, 0.81),   # 0.8 > 0.75
    (3.0, 0.89),   # 0.7 < 0.75
    (0.0, 0.81),   # J = TPR: the largest τ that still catches every failure
    (0.5, 0.81),
])
def test_youden_alpha_moves_the_optimum(alpha, tau):
    got, thr, curve = youden_threshold(EMAX, FAILED, CALIB, TAUS, alpha=alpha)
    assert got == tau and thr == pytest.approx(100 * tau)
    i = int(np.flatnonzero(curve.taus == 0.81)[0])
    assert (curve.tpr[i], curve.fpr[i]) == (1.0, pytest.approx(0.1))
    assert curve.j[i] == pytest.approx(1 - alpha / 10)


def test_youden_defaults_alpha_2_on_the_half_percent_grid():
    tau, thr, curve = youden_threshold(EMAX, FAILED, CALIB)
    assert len(curve.taus) == 101 and curve.taus[0] == 0.5 and curve.taus[-1] == 1.0
    assert tau == 0.815 and thr == pytest.approx(81.5)  # alpha 3 would give 0.895


def test_youden_accepts_the_ends_of_the_grid():
    # τ = 0 → threshold min(calib): everything flagged, J = 1 − 2 = −1; τ = 1 → nothing, J = 0.
    tau, thr, curve = youden_threshold(EMAX, FAILED, CALIB, [0.0, 1.0])
    assert (tau, thr) == (1.0, 100.0)
    np.testing.assert_allclose(curve.j, [-1.0, 0.0])


@pytest.mark.parametrize("kwargs, message", [
    ({"taus": [0.5, 1.5]}, r"taus must lie in \[0, 1\]"),
    ({"taus": [-0.1, 0.5]}, r"taus must lie in \[0, 1\]"),
    ({"taus": [0.5, np.nan]}, "taus has NaN"),
    ({"alpha": -1.0}, "alpha must be a finite number >= 0"),
    ({"alpha": np.nan}, "alpha must be a finite number >= 0"),
    ({"alpha": np.inf}, "alpha must be a finite number >= 0"),
    ({"episode_max": np.r_[EMAX[:-1], np.nan]}, "episode_max has NaN"),
    ({"calib_distances": np.r_[CALIB, np.inf]}, "calib_distances has NaN"),
    ({"failed": np.zeros(14, bool)}, r"both failed and successful trajectories \(got 0 failed of 14\)"),
])
def test_youden_bad_input(kwargs, message):
    args = {"episode_max": EMAX, "failed": FAILED, "calib_distances": CALIB} | kwargs
    with pytest.raises(ValueError, match=message):
        youden_threshold(**args)
