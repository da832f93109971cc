"""Edge cases of the episode metrics against hand-worked answers and independent references
(scipy, a brute-force bootstrap): boundaries of the input checks, error messages
that name the offending argument, and the defaults callers rely on."""

from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest
from scipy.stats import binomtest, norm, spearmanr, ttest_ind

from reconvla_ur5.reliability import metrics

Z_975 = 1.959963984540054  # Φ⁻¹(0.975), from tables


# --- error messages name the argument at fault ------------------------------------------------

@pytest.mark.parametrize("call, message", [
    (lambda: metrics.aggregate([1.0, np.nan], "max"), "step_scores has NaN"),
    (lambda: metrics.spearman([1.0, np.nan, 2.0], [1, 0, 1]), "scores has NaN"),
    (lambda: metrics.spearman([1.0, 2.0, 3.0], [1.0, np.nan, 0.0]), "success has NaN"),
    # Without the length check the mismatch would surface as numpy's matmul error instead.
    (lambda: metrics.spearman([1.0, 2.0, 3.0], [1, 0]), "success has 2 entries; expected 3"),
    (lambda: metrics.cohens_d([1.0, 2.0], [1, 0]), "at least 3 episodes"),
    (lambda: metrics.clustered_mean_interval([1.0, 0.0], [[1], [2]]), "clusters must be a 1-D"),
])
def test_errors_name_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@pytest.mark.parametrize("confidence", [0.0, 1.0, 1.5, -0.2])
def test_clustered_mean_interval_rejects_confidence_outside_the_open_unit_interval(confidence):
    # 0 and 1 are the closed ends (norm.ppf gives 0-width / infinite bounds), 1.5 gives NaN.
    with pytest.raises(ValueError, match="confidence must be in"):
        metrics.clustered_mean_interval([1.0, 0.0, 1.0], [1, 2, 2], confidence)


# --- spearman: any numeric second argument ------------------------------------------------------

@pytest.mark.parametrize("kind", [Fraction, Decimal])
def test_spearman_accepts_exact_number_types(kind):
    # Python's exact numbers (an object array to numpy) are numeric too: same ρ as on floats.
    x = [0.3, 1.2, -0.5, 2.0, 0.9, 1.2]
    y = [1, 3, 2, 5, 4, 4]
    as_kind = [kind(v) / 4 for v in y]
    assert metrics.spearman(x, as_kind) == pytest.approx(spearmanr(x, y).statistic, abs=1e-12)


# --- cohens_d at its smallest size and inside episode_metrics ------------------------------------

def test_cohens_d_with_exactly_three_episodes():
    # Failures 2, 4 (mean 3, SS 2), one success 1 (SS 0): pooled var = 2 / (3 − 2) = 2,
    # d = (3 − 1) / √2 = √2.
    assert metrics.cohens_d([2.0, 4.0, 1.0], [0, 0, 1]) == pytest.approx(np.sqrt(2), rel=1e-12)


def _d_from_student_t(fail, succ):
    """d = t·√(1/n_f + 1/n_s), t the equal-variance two-sample t statistic (same pooled SD)."""
    t = ttest_ind(fail, succ, equal_var=True).statistic
    return t * np.sqrt(1 / len(fail) + 1 / len(succ))


def test_episode_metrics_reports_cohens_d_and_nan_when_undefined():
    rng = np.random.default_rng(4)
    ok = np.arange(30) % 3 != 0
    s = rng.normal(np.where(ok, 0.0, 1.0))
    out = metrics.episode_metrics(s, ok)
    assert out["cohens_d"] == pytest.approx(_d_from_student_t(s[~ok], s[ok]), rel=1e-10)
    # Pooled SD 0 (each group constant): d is NaN, the rank metrics are still reported.
    out = metrics.episode_metrics([1.0, 1.0, 2.0, 2.0], [1, 1, 0, 0])
    assert isinstance(out["cohens_d"], float) and np.isnan(out["cohens_d"])
    assert out["auroc"] == 1.0 and out["a12"] == 0.0
    # Constant scores: ρ (and d) undefined, NaN; every pair a tie: A12 = AUC = ½, Cliff's d 0.
    out = metrics.episode_metrics([2.0, 2.0, 2.0], [1, 0, 1])
    assert np.isnan(out["spearman"]) and np.isnan(out["cohens_d"])
    assert (out["a12"], out["auroc"], out["cliff_delta"]) == (0.5, 0.5, 0.0)
    # Inputs it cannot use are still refused, not turned into NaN.
    with pytest.raises(ValueError, match="NaN or infinite"):
        metrics.episode_metrics([1.0, float("nan")], [1, 0])


# --- auroc_difference_interval at its defaults ----------------------------------------------------

def _pairwise_auc(fail, succ):
    """AUC per resample row by counting pairs: P(fail > succ) + ½P(=)."""
    gt = fail[:, :, None] > succ[:, None, :]
    eq = fail[:, :, None] == succ[:, None, :]
    return (gt + 0.5 * eq).mean(axis=(1, 2))


def test_auroc_difference_interval_defaults_are_2000_resamples_seed_0_95_percent():
    """The documented paired bootstrap redone by brute force: seed 0, successes' indices drawn
    first then failures', each group keeping its size; AUC by counting pairs."""
    rng = np.random.default_rng(11)
    ok = np.arange(18) % 3 != 0  # 12 successes, 6 failures (72 pairs)
    a = rng.normal(np.where(ok, 0.0, 1.0))  # no ties: the quantiles move with every draw
    b = rng.normal(size=18)
    draw = np.random.default_rng(0)
    g, f = np.flatnonzero(ok), np.flatnonzero(~ok)
    gi = g[draw.integers(0, g.size, size=(2000, g.size))]
    fi = f[draw.integers(0, f.size, size=(2000, f.size))]
    diff = _pairwise_auc(a[fi], a[gi]) - _pairwise_auc(b[fi], b[gi])
    ref = np.quantile(diff, [0.025, 0.975])
    _, lo, hi = metrics.auroc_difference_interval(a, b, ok)
    assert (lo, hi) == pytest.approx(tuple(ref), abs=1e-12)


# --- clustered_mean_interval with the fewest clusters allowed ------------------------------------

def test_clustered_mean_interval_with_two_clusters_by_hand():
    # Cluster A = {1, 1}, B = {0}: mean 2/3, residual sums e_A = 2/3, e_B = −2/3;
    # (statsmodels' CRV1 agreement on many cluster layouts is in test_paired_stats)
    # Var = G/(G−1)·Σe²/N² = 2·(8/9)/9 = 16/81, SE = 4/9.
    y, g = np.array([1.0, 1.0, 0.0]), np.array(["A", "A", "B"])
    mean, lo, hi = metrics.clustered_mean_interval(y, g)
    assert mean == pytest.approx(2 / 3, abs=1e-15)
    assert (lo, hi) == pytest.approx((2 / 3 - Z_975 * 4 / 9, 2 / 3 + Z_975 * 4 / 9), abs=1e-14)


# --- metric_intervals at its defaults and with one episode per outcome ----------------------------

def test_metric_intervals_defaults_are_2000_resamples_seed_0_95_percent():
    """The documented stratified bootstrap redone by brute force at the defaults: A12 and AUC by
    counting pairs, |ρ| as scipy's Pearson r of each resample's ranks against the 0/1 labels."""
    from scipy.stats import pearsonr, rankdata

    rng = np.random.default_rng(14)  # AUC ≈ 0.65: both ends move with the draws
    ok = np.arange(20) % 2 == 0
    s = rng.normal(np.where(ok, 0.0, 0.8))
    draw = np.random.default_rng(0)
    gs = s[ok][draw.integers(0, 10, size=(2000, 10))]   # successes first,
    fs = s[~ok][draw.integers(0, 10, size=(2000, 10))]  # then failures
    auc = _pairwise_auc(fs, gs)
    label = np.broadcast_to(np.r_[np.ones(10), np.zeros(10)], (2000, 20))
    rho = pearsonr(rankdata(np.hstack([gs, fs]), axis=1), label, axis=1).statistic
    q = [0.025, 0.975]
    ref = {"auroc": auc, "a12": 1 - auc, "cliff_delta": np.abs(2 * auc - 1), "abs_spearman": np.abs(rho)}
    got = metrics.metric_intervals(s, ok)
    for key, values in ref.items():
        assert got[key] == pytest.approx(tuple(np.quantile(values, q)), abs=1e-12), key
    # auroc_interval draws the same resamples at the same defaults.
    assert metrics.auroc_interval(s, ok) == pytest.approx(tuple(np.quantile(auc, q)), abs=1e-12)


def test_metric_intervals_with_one_success_and_one_failure():
    # Every resample is the same two episodes, fully separated: |ρ| = 1 (scipy: ρ = −1), d = 1,
    # AUC = 1, A12 = 0 — the ranks' sum of squares here is only ½, still a defined ρ.
    assert spearmanr([0.0, 1.0], [1, 0]).statistic == pytest.approx(-1.0)
    got = metrics.metric_intervals([0.0, 1.0], [1, 0], n_resamples=100)
    assert got == {"abs_spearman": (1.0, 1.0), "a12": (0.0, 0.0), "cliff_delta": (1.0, 1.0),
                   "auroc": (1.0, 1.0)}


@pytest.mark.parametrize("kwargs", [{"confidence": 0.0}, {"n_resamples": 150.5}])
def test_bootstrap_options_reject_the_closed_end_and_fractional_counts(kwargs):
    with pytest.raises(ValueError, match="confidence|n_resamples"):
        metrics.auroc_interval([0.0, 1.0, 2.0, 3.0], [1, 0, 1, 0], **kwargs)


def test_bootstrap_accepts_exactly_100_resamples():
    # One success, one failure, fully separated: every resample has AUC 1.
    assert metrics.auroc_interval([0.0, 1.0], [1, 0], n_resamples=100) == (1.0, 1.0)


# --- wilson_interval: counts, z and the [0, 1] clip ---------------------------------------------

@pytest.mark.parametrize("successes, n", [(2.5, 10), (2, 10.5), (True, 5), (1, True)])
def test_counts_must_be_integers_not_bools(successes, n):
    with pytest.raises(ValueError, match="successes and n must be integers"):
        metrics.wilson_interval(successes, n)


@pytest.mark.parametrize("k", [0, 1])
def test_wilson_one_trial(k):
    # n = 1: the interval is [0, z²/(1 + z²)] for a failure and [1/(1 + z²), 1] for a success.
    z2 = Z_975 ** 2
    expected = (0.0, z2 / (1 + z2)) if k == 0 else (1 / (1 + z2), 1.0)
    assert metrics.wilson_interval(k, 1) == pytest.approx(expected, abs=1e-15)
    ci = binomtest(k, 1).proportion_ci(confidence_level=0.95, method="wilson")
    assert metrics.wilson_interval(k, 1) == pytest.approx((ci.low, ci.high), abs=1e-12)


@pytest.mark.parametrize("z", [0.0, -1.0, np.inf, np.nan])
def test_wilson_rejects_z_that_is_not_positive_finite(z):
    with pytest.raises(ValueError, match="z must be a positive finite number"):
        metrics.wilson_interval(3, 10, z)


def test_wilson_with_z_below_one_is_scipys_50_percent_interval():
    z = norm.ppf(0.75)  # ≈ 0.674
    ci = binomtest(7, 20).proportion_ci(confidence_level=0.5, method="wilson")
    assert metrics.wilson_interval(7, 20, z) == pytest.approx((ci.low, ci.high), abs=1e-12)


@pytest.mark.parametrize("n", [16, 27, 38, 40])
@pytest.mark.parametrize("all_succeeded", [True, False])
def test_wilson_bounds_stay_inside_the_unit_interval(n, all_succeeded):
    # In exact arithmetic the far bound is 1 (all succeeded) or 0 (none did); the raw
    # centre ± half overshoots by an ulp (upper for n = 16, 40; lower for n = 27, 38), and
    # the documented [0, 1] clip must catch it.
    lo, hi = metrics.wilson_interval(n if all_succeeded else 0, n)
    assert 0.0 <= lo <= hi <= 1.0
