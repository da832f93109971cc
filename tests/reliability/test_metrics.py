"""Metrics against scipy / scikit-learn (random data with ties) and known values."""

import numpy as np
import pytest
from scipy.stats import binomtest, mannwhitneyu, spearmanr
from sklearn.metrics import roc_auc_score

from reconvla_ur5.reliability import metrics


def _data(seed, n=60, ties=True):
    rng = np.random.default_rng(seed)
    scores = rng.normal(size=n)
    if ties:
        scores = np.round(scores, 1)  # many ties
    success = rng.random(n) < 0.5 + 0.3 * np.tanh(-scores)
    return scores, success


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("ties", [True, False])
def test_rank_metrics_agree_with_scipy_and_sklearn(seed, ties):
    s, ok = _data(seed, ties=ties)
    assert metrics.spearman(s, ok) == pytest.approx(spearmanr(s, ok).statistic, abs=1e-9)
    assert metrics.auroc(s, ok) == pytest.approx(roc_auc_score(~ok, s), abs=1e-9)
    u = mannwhitneyu(s[ok], s[~ok]).statistic / (ok.sum() * (~ok).sum())
    assert metrics.a12(s, ok) == pytest.approx(u, abs=1e-9)
    brute = np.mean((s[ok][:, None] > s[~ok][None, :])
                    + 0.5 * (s[ok][:, None] == s[~ok][None, :]))
    assert metrics.a12(s, ok) == pytest.approx(brute, abs=1e-12)
    assert metrics.cliff_delta(s, ok) == pytest.approx(2 * abs(u - 0.5), abs=1e-9)
    assert metrics.a12(s, ok) + metrics.auroc(s, ok) == pytest.approx(1.0, abs=1e-12)


def test_spearman_on_general_numbers_with_ties():
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 5, 40), rng.integers(0, 4, 40)
    assert metrics.spearman(x, y) == pytest.approx(spearmanr(x, y).statistic, abs=1e-9)


def test_separation_extremes():
    s = np.array([0.1, 0.2, 0.3, 0.7, 0.8])
    ok = np.array([1, 1, 1, 0, 0], dtype=bool)
    assert metrics.a12(s, ok) == 0.0 and metrics.auroc(s, ok) == 1.0
    assert metrics.cliff_delta(s, ok) == 1.0
    assert metrics.a12(np.ones(4), [1, 0, 1, 0]) == 0.5


def test_cohens_d_pooled_sd_by_hand():
    fail = np.array([4.0, 6.0, 8.0])       # mean 6, var 4
    succ = np.array([1.0, 2.0, 3.0, 4.0])  # mean 2.5, var 5/3
    pooled = np.sqrt((2 * 4 + 3 * 5 / 3) / 5)
    s = np.concatenate([fail, succ])
    ok = np.array([0, 0, 0, 1, 1, 1, 1], dtype=bool)
    assert metrics.cohens_d(s, ok) == pytest.approx(3.5 / pooled, rel=1e-12)
    with pytest.raises(ValueError, match="pooled standard deviation is 0"):
        metrics.cohens_d([1.0, 1.0, 2.0, 2.0], [1, 1, 0, 0])


@pytest.mark.parametrize("k,n", [(0, 20), (1, 29), (15, 148), (81, 263), (20, 20), (7, 10)])
def test_wilson_matches_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = metrics.wilson_interval(k, n)
    assert lo == pytest.approx(ci.low, abs=1e-12) and hi == pytest.approx(ci.high, abs=1e-12)


def test_wilson_textbook_values():
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score).
    assert metrics.wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert metrics.wilson_interval(15, 148) == pytest.approx((0.0624, 0.1605), abs=1e-4)
    # 0 of n: the upper end has the closed form z² / (n + z²).
    z2 = metrics.Z_95 ** 2
    assert metrics.wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)), abs=1e-15)
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        metrics.wilson_interval(5, 4)


def test_aggregate_and_summary():
    assert metrics.aggregate([1.0, 3.0, 2.0], "max") == 3.0
    assert metrics.aggregate([1.0, 3.0, 2.0], "mean") == 2.0
    assert metrics.aggregate([1.0, 3.0, 2.0], "final") == 2.0
    with pytest.raises(ValueError, match="how must be one of max, mean, final"):
        metrics.aggregate([1.0], "median")
    s, ok = _data(0)
    out = metrics.episode_metrics(s, ok)
    assert set(out) == {"spearman", "a12", "cliff_delta", "cohens_d", "auroc"}


def test_bad_input():
    with pytest.raises(ValueError, match="both successes and failures"):
        metrics.a12([1.0, 2.0], [True, True])
    with pytest.raises(ValueError, match="scores has NaN"):
        metrics.auroc([1.0, np.nan], [True, False])
    with pytest.raises(ValueError, match="success has 1 entries; expected 2"):
        metrics.auroc([1.0, 2.0], [True])
    with pytest.raises(ValueError, match="success must hold booleans"):
        metrics.a12([1.0, 2.0], [0.5, 1.0])
    with pytest.raises(ValueError, match="constant"):
        metrics.spearman([1.0, 1.0, 1.0], [1, 0, 1])


@pytest.mark.parametrize("seed", range(3))
def test_auroc_interval_agrees_with_scipy_bootstrap(seed):
    """Both resample failures and successes independently (two-sample percentile bootstrap);
    the intervals differ only by Monte Carlo error."""
    from scipy.stats import bootstrap

    s, ok = _data(seed, n=80)
    lo, hi = metrics.auroc_interval(s, ok, n_resamples=4000, seed=seed)
    auc = lambda fail, succ, axis=-1: np.mean(  # noqa: E731 — P(fail > succ) + ½P(=), batched over axis 0
        (fail[..., :, None] > succ[..., None, :]) + 0.5 * (fail[..., :, None] == succ[..., None, :]), axis=(-2, -1))
    ref = bootstrap((s[~ok], s[ok]), auc, method="percentile", n_resamples=4000, vectorized=True,
                    random_state=seed).confidence_interval
    assert lo <= metrics.auroc(s, ok) <= hi
    assert lo == pytest.approx(ref.low, abs=0.03) and hi == pytest.approx(ref.high, abs=0.03)
    assert metrics.auroc_interval(s, ok, n_resamples=4000, seed=seed) == (lo, hi)  # seeded


def test_auroc_interval_covers_the_known_auc():
    """Failures ~ N(δ, 1), successes ~ N(0, 1): AUC = Φ(δ/√2); the 95 % interval covers it in
    about 95 % of 200 campaigns of 24 successes and 56 failures."""
    from scipy.stats import norm

    delta = 0.8
    truth = norm.cdf(delta / np.sqrt(2))
    rng = np.random.default_rng(0)
    covered = 0
    for i in range(200):
        s = np.concatenate([rng.normal(0, 1, 24), rng.normal(delta, 1, 56)])
        ok = np.arange(80) < 24
        lo, hi = metrics.auroc_interval(s, ok, n_resamples=500, seed=i)
        covered += lo <= truth <= hi
    assert 0.88 <= covered / 200 <= 0.99


def test_fisher_exact_p_by_the_hypergeometric_sum():
    """19/20 vs 7/20: the two-sided p sums the tables as or less likely than the observed one."""
    from math import comb

    def p_table(k):  # k successes in group a, margins fixed (26 successes, 40 trials, 20 each)
        return comb(20, k) * comb(20, 26 - k) / comb(40, 26)

    observed = p_table(19)
    expected = sum(p_table(k) for k in range(6, 21) if p_table(k) <= observed * (1 + 1e-7))
    assert metrics.fisher_exact_p(19, 20, 7, 20) == pytest.approx(expected, rel=1e-9)
    assert metrics.fisher_exact_p(19, 20, 7, 20) == pytest.approx(0.00014, abs=1e-5)
    assert metrics.fisher_exact_p(5, 10, 5, 10) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        metrics.fisher_exact_p(3, 2, 1, 2)


def test_auroc_interval_bad_input():
    s, ok = _data(0)
    with pytest.raises(ValueError, match="confidence"):
        metrics.auroc_interval(s, ok, confidence=1.5)
    with pytest.raises(ValueError, match="n_resamples"):
        metrics.auroc_interval(s, ok, n_resamples=10)
    with pytest.raises(ValueError, match="both successes and failures"):
        metrics.auroc_interval(s, np.ones_like(ok))
