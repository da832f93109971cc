"""Paired tests (McNemar, stratified), the cluster-robust mean interval and the bootstrap
intervals of the episode metrics, against statsmodels / scipy and known answers."""

import numpy as np
import pytest
from scipy.stats import binomtest, norm, spearmanr
from statsmodels.stats.contingency_tables import StratifiedTable, mcnemar

from reconvla_ur5.reliability import metrics


def _data(seed, n=60):
    rng = np.random.default_rng(seed)
    scores = np.round(rng.normal(size=n), 1)  # many ties
    success = rng.random(n) < 0.5 + 0.3 * np.tanh(-scores)
    return scores, success


# --- paired counts and McNemar ----------------------------------------------------------------

def test_paired_counts_by_hand_and_bad_input():
    a = [1, 1, 0, 0, 1, 0, 1]
    b = [1, 0, 1, 0, 0, 0, 1]
    assert metrics.paired_counts(a, b) == (2, 2, 1, 2)
    assert all(type(k) is int for k in metrics.paired_counts(a, b))
    rng = np.random.default_rng(0)
    x, y = rng.random(500) < 0.6, rng.random(500) < 0.4
    n11, n10, n01, n00 = metrics.paired_counts(x, y)
    assert (n11, n10, n01, n00) == (np.sum(x & y), np.sum(x & ~y), np.sum(~x & y), np.sum(~x & ~y))
    with pytest.raises(ValueError, match="b has 2 entries; expected 3"):
        metrics.paired_counts([1, 0, 1], [1, 0])
    with pytest.raises(ValueError, match="at least one paired trial"):
        metrics.paired_counts([], [])
    with pytest.raises(ValueError, match="a must hold booleans"):
        metrics.paired_counts([0.5, 1], [1, 0])


_LARGE = [(0, 1), (1, 0), (0, 0), (3, 3), (250, 250), (250, 251), (500, 430), (430, 500),
          (9800, 10000), (40, 0), (0, 400), (1234, 1100)]


def test_mcnemar_exact_matches_statsmodels_and_scipy():
    for b, c in [(b, c) for b in range(26) for c in range(26)] + _LARGE:
        p = metrics.mcnemar_exact_p(b, c)
        table = [[7, b], [c, 5]]  # the concordant cells must not matter
        assert p == pytest.approx(mcnemar(table, exact=True).pvalue, rel=1e-12, abs=1e-300), (b, c)
        if b + c:
            assert p == pytest.approx(binomtest(b, b + c, 0.5).pvalue, rel=1e-9, abs=1e-300), (b, c)
        assert metrics.mcnemar_exact_p(c, b) == p, (b, c)  # symmetric


def test_mcnemar_known_values_and_bad_input():
    assert metrics.mcnemar_exact_p(0, 0) == 1.0  # no discordant pair: no evidence
    assert metrics.mcnemar_exact_p(1, 0) == 1.0
    assert metrics.mcnemar_exact_p(5, 0) == pytest.approx(2 / 32, rel=1e-14)
    assert metrics.mcnemar_exact_p(6, 0) == pytest.approx(2 / 64, rel=1e-14)
    # 2·P(X ≤ 1), X ~ Bin(8, ½) = 2·9/256
    assert metrics.mcnemar_exact_p(1, 7) == pytest.approx(18 / 256, rel=1e-14)
    for bad in [(-1, 3), (2.5, 3), (True, 3), ("3", 1), (None, 1)]:
        with pytest.raises(ValueError, match="non-negative integers"):
            metrics.mcnemar_exact_p(*bad)


def test_mcnemar_on_paired_data_is_not_the_unpaired_fisher_test():
    """Easy and hard trials make most pairs concordant: 75 % vs 63 % success on the same 200
    trials. The paired test sees 30 vs 6 discordant pairs (p ≈ 5e-5); Fisher's test, which
    wrongly treats the two columns as independent samples, sees only the rates (p ≈ 0.01)."""
    n11, n10, n01, n00 = 120, 30, 6, 44
    a = np.r_[np.ones(n11 + n10), np.zeros(n01 + n00)].astype(bool)
    b = np.r_[np.ones(n11), np.zeros(n10), np.ones(n01), np.zeros(n00)].astype(bool)
    assert metrics.paired_counts(a, b) == (n11, n10, n01, n00)
    p_paired = metrics.mcnemar_exact_p(n10, n01)
    p_fisher = metrics.fisher_exact_p(int(a.sum()), a.size, int(b.sum()), b.size)
    assert p_paired < 1e-4 and p_fisher > 5e-3
    assert p_paired == pytest.approx(binomtest(6, 36).pvalue, rel=1e-9)


# --- stratified McNemar -----------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(8))
def test_stratified_equals_the_binomial_test_on_pooled_counts(seed):
    rng = np.random.default_rng(seed)
    strata = [tuple(int(v) for v in rng.integers(0, 12, size=2)) for _ in range(rng.integers(1, 7))]
    b, c = sum(s[0] for s in strata), sum(s[1] for s in strata)
    p = metrics.stratified_mcnemar_exact_p(strata)
    expected = binomtest(b, b + c, 0.5).pvalue if b + c else 1.0
    assert p == pytest.approx(expected, rel=1e-9)
    assert metrics.stratified_mcnemar_exact_p(np.array(strata)) == p  # an (k, 2) array works


@pytest.mark.parametrize("b,c", [(0, 0), (1, 0), (9, 2), (14, 30), (300, 260)])
def test_one_stratum_is_plain_mcnemar(b, c):
    assert metrics.stratified_mcnemar_exact_p([(b, c)]) == metrics.mcnemar_exact_p(b, c)


@pytest.mark.parametrize("seed", range(4))
def test_cmh_over_per_pair_tables_is_mcnemar_on_pooled_counts(seed):
    """Each pair (trial i of A and B) is a stratum with the 2×2 table rows = mode, columns =
    success/failure. The CMH statistic over those tables equals (B − C)²/(B + C) from the
    pooled discordant counts, whatever the task mix: the stratified test is the matched-pairs
    CMH test, made exact."""
    rng = np.random.default_rng(seed)
    n_tasks, per_task = 4, 30
    p_task = rng.uniform(0.2, 0.9, n_tasks)
    tables, strata = [], []
    for t in range(n_tasks):
        a = rng.random(per_task) < p_task[t] + 0.08
        b = rng.random(per_task) < p_task[t]
        _, n10, n01, _ = metrics.paired_counts(a, b)
        strata.append((n10, n01))
        for ai, bi in zip(a, b):
            tables.append([[int(ai), 1 - int(ai)], [int(bi), 1 - int(bi)]])
    big_b, big_c = map(sum, zip(*strata))
    assert big_b + big_c > 0
    cmh = StratifiedTable(np.array(tables, dtype=float).transpose(1, 2, 0))
    stat = cmh.test_null_odds(correction=False).statistic
    assert stat == pytest.approx((big_b - big_c) ** 2 / (big_b + big_c), rel=1e-10)
    p = metrics.stratified_mcnemar_exact_p(strata)
    assert p == metrics.mcnemar_exact_p(big_b, big_c)


def test_opposite_effects_in_two_tasks_cancel_in_the_stratified_test():
    """A is much better on task 1 (10 vs 0 discordant pairs), B on task 2 (0 vs 10): each
    task's own test is significant, the pooled test finds no common direction (p = 1). The
    stratified test answers 'is one mode better overall', not 'does the mode matter'."""
    per_task = [(10, 0), (0, 10)]
    assert all(metrics.mcnemar_exact_p(b, c) < 0.005 for b, c in per_task)
    assert metrics.stratified_mcnemar_exact_p(per_task) == 1.0
    # …whereas small consistent effects that no single task shows do add up.
    consistent = [(5, 1), (5, 1), (5, 1), (5, 1)]
    assert all(metrics.mcnemar_exact_p(b, c) > 0.2 for b, c in consistent)
    assert metrics.stratified_mcnemar_exact_p(consistent) < 0.005


def test_stratified_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        metrics.stratified_mcnemar_exact_p([])
    with pytest.raises(ValueError, match=r"strata\[1\] must be a \(b, c\) pair"):
        metrics.stratified_mcnemar_exact_p([(1, 2), (1, 2, 3)])
    with pytest.raises(ValueError, match="non-negative integers"):
        metrics.stratified_mcnemar_exact_p([(1, 2), (-1, 2)])


# --- cluster-robust mean interval -------------------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_clustered_mean_interval_matches_statsmodels(seed, confidence):
    import statsmodels.api as sm

    rng = np.random.default_rng(seed)
    n_groups = int(rng.integers(2, 15))
    sizes = rng.integers(1, 12, size=n_groups)  # unequal clusters, some of size 1
    g = np.repeat(rng.permutation(n_groups) * 7 + 3, sizes)  # non-contiguous labels
    y = (rng.random(g.size) < rng.uniform(0.3, 0.9)).astype(float)
    if seed % 2:  # continuous values too
        y = rng.normal(size=g.size)
    order = rng.permutation(g.size)  # clusters need not be contiguous
    y, g = y[order], g[order]
    fit = sm.OLS(y, np.ones(y.size)).fit(cov_type="cluster", cov_kwds={"groups": g})
    (ref_lo, ref_hi), = fit.conf_int(alpha=1 - confidence)
    mean, lo, hi = metrics.clustered_mean_interval(y, g, confidence)
    assert mean == pytest.approx(fit.params[0], abs=1e-10)
    assert lo == pytest.approx(ref_lo, abs=1e-10) and hi == pytest.approx(ref_hi, abs=1e-10)
    names = np.array([f"episode-{v}" for v in g])  # any labels
    assert metrics.clustered_mean_interval(y, names, confidence) == pytest.approx((mean, lo, hi),
                                                                                abs=1e-14)


def test_clustered_mean_interval_clip_and_bad_input():
    y = np.array([1.0] * 9 + [0.0])
    g = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 3])
    mean, lo, hi = metrics.clustered_mean_interval(y, g)
    assert mean == 0.9 and hi > 1.0  # unclipped by default
    assert metrics.clustered_mean_interval(y, g, clip=True) == (0.9, lo, 1.0)
    with pytest.raises(ValueError, match="at least 2 clusters; got 1"):
        metrics.clustered_mean_interval([1.0, 0.0, 1.0], [5, 5, 5])
    with pytest.raises(ValueError, match="clusters has 2 entries; expected 3"):
        metrics.clustered_mean_interval([1.0, 0.0, 1.0], [1, 2])
    with pytest.raises(ValueError, match="values has NaN"):
        metrics.clustered_mean_interval([1.0, np.nan], [1, 2])
    with pytest.raises(ValueError, match="confidence"):
        metrics.clustered_mean_interval([1.0, 0.0], [1, 2], confidence=95)


def test_clustered_interval_is_wider_and_covers_under_within_episode_correlation():
    """80 episodes × 20 decisions; each episode's coverage rate p_g ~ Beta(1.4, 0.6) (mean
    0.7, intra-episode correlation 1/3). The naive binomial (Wilson) interval treats the 1600
    decisions as independent and covers 0.7 only about half the time; the cluster-robust one
    is about 3× wider and covers it at close to the nominal 95 % (94.4 % in 4000 repetitions;
    the normal quantile undercovers a little with few clusters, so the bound allows 2 SE of
    400 repetitions below that)."""
    rng = np.random.default_rng(0)
    n_groups, per_group, mu, reps = 80, 20, 0.7, 400
    g = np.repeat(np.arange(n_groups), per_group)
    covered = covered_naive = wider = 0
    for _ in range(reps):
        p = rng.beta(2 * mu, 2 * (1 - mu), n_groups)
        y = (rng.random((n_groups, per_group)) < p[:, None]).astype(float).ravel()
        _, lo, hi = metrics.clustered_mean_interval(y, g)
        naive_lo, naive_hi = metrics.wilson_interval(int(y.sum()), y.size)
        covered += lo <= mu <= hi
        covered_naive += naive_lo <= mu <= naive_hi
        wider += (hi - lo) > 2 * (naive_hi - naive_lo)
    assert 0.92 <= covered / reps <= 0.98
    assert covered_naive / reps < 0.75
    assert wider == reps


# --- bootstrap intervals of the episode metrics -----------------------------------------------

# auroc_interval's outputs before it shared its resampling with metric_intervals (numpy's
# PCG64 stream, ``Generator.integers``): the refactor must leave them bit-identical.
_PINNED = {0: ((0.604029605263158, 0.8470600328947367), (0.6125411184210526, 0.8327713815789473)),
           1: ((0.5841170634920634, 0.8174603174603174), (0.6023412698412699, 0.7956349206349207)),
           2: ((0.5397586872586873, 0.7841698841698842), (0.5621621621621622, 0.7753474903474903))}


def _bootstrap_by_hand(s, ok, n_resamples, seed, confidence):
    """The documented resampling redone in loops: successes drawn first, then failures, each
    keeping its size; each metric from scipy / brute force on every resample."""
    rng = np.random.default_rng(seed)
    g, f = s[ok], s[~ok]
    gi = rng.integers(0, g.size, size=(n_resamples, g.size))
    fi = rng.integers(0, f.size, size=(n_resamples, f.size))
    label = np.r_[np.ones(g.size), np.zeros(f.size)]
    out = {"abs_spearman": [], "a12": [], "cliff_delta": [], "auroc": []}
    for k in range(n_resamples):
        gs, fs = g[gi[k]], f[fi[k]]
        a = np.mean((gs[:, None] > fs[None, :]) + 0.5 * (gs[:, None] == fs[None, :]))
        out["a12"].append(a)
        out["auroc"].append(np.mean((fs[:, None] > gs[None, :]) + 0.5 * (fs[:, None] == gs[None, :])))
        out["cliff_delta"].append(2 * abs(a - 0.5))
        out["abs_spearman"].append(abs(spearmanr(np.r_[gs, fs], label).statistic))
    q = [(1 - confidence) / 2, (1 + confidence) / 2]
    return {key: tuple(np.quantile(v, q)) for key, v in out.items()}


@pytest.mark.parametrize("seed", range(3))
def test_auroc_interval_is_pinned(seed):
    s, ok = _data(seed, n=70 + seed)
    default, small = _PINNED[seed]
    assert metrics.auroc_interval(s, ok, seed=seed) == default
    assert metrics.auroc_interval(s, ok, confidence=0.9, n_resamples=500, seed=seed + 10) == small
    by_hand = _bootstrap_by_hand(s, ok, 500, seed + 10, 0.9)["auroc"]
    assert small == pytest.approx(by_hand, abs=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_metric_intervals_match_a_recomputation_by_hand(seed):
    s, ok = _data(seed + 5, n=50)
    got = metrics.metric_intervals(s, ok, confidence=0.9, n_resamples=300, seed=seed)
    by_hand = _bootstrap_by_hand(s, ok, 300, seed, 0.9)
    assert set(got) == {"abs_spearman", "a12", "cliff_delta", "auroc"}
    for key in got:
        assert got[key] == pytest.approx(by_hand[key], abs=1e-12), key
    assert got["auroc"] == metrics.auroc_interval(s, ok, confidence=0.9, n_resamples=300, seed=seed)


@pytest.mark.parametrize("seed", range(4))
def test_metric_intervals_share_auroc_interval_draws_and_contain_the_estimates(seed):
    rng = np.random.default_rng(seed)
    ok = np.arange(100) < 40
    s = np.round(rng.normal(np.where(ok, 0.0, 1.0), 1.0), 2)  # clear separation, some ties
    got = metrics.metric_intervals(s, ok, seed=seed)
    assert got["auroc"] == metrics.auroc_interval(s, ok, seed=seed)
    point = metrics.episode_metrics(s, ok)
    point["abs_spearman"] = abs(point["spearman"])
    for key, (lo, hi) in got.items():
        assert lo <= point[key] <= hi, key
    assert got["a12"] == pytest.approx((1 - got["auroc"][1], 1 - got["auroc"][0]), abs=1e-12)


def test_metric_intervals_cover_the_known_auc():
    """Successes ~ N(0, 1), failures ~ N(δ, 1): AUC = Φ(δ/√2), A12 = 1 − AUC, d = 2·AUC − 1;
    the 95 % intervals cover them in about 95 % of 200 campaigns of 40 + 40 episodes."""
    delta = 1.0
    auc = norm.cdf(delta / np.sqrt(2))
    truth = {"auroc": auc, "a12": 1 - auc, "cliff_delta": 2 * auc - 1}
    rng = np.random.default_rng(1)
    ok = np.arange(80) < 40
    covered = dict.fromkeys(truth, 0)
    for i in range(200):
        s = np.where(ok, rng.normal(0, 1, 80), rng.normal(delta, 1, 80))
        got = metrics.metric_intervals(s, ok, n_resamples=500, seed=i)
        for key, value in truth.items():
            covered[key] += got[key][0] <= value <= got[key][1]
    for key, count in covered.items():
        assert 0.88 <= count / 200 <= 0.99, (key, count)


def test_metric_intervals_bad_input_and_tiny_groups():
    s, ok = _data(0)
    with pytest.raises(ValueError, match="confidence"):
        metrics.metric_intervals(s, ok, confidence=1.0)
    with pytest.raises(ValueError, match="n_resamples"):
        metrics.metric_intervals(s, ok, n_resamples=99)
    with pytest.raises(ValueError, match="n_resamples"):
        metrics.metric_intervals(s, ok, n_resamples=True)
    with pytest.raises(ValueError, match="both successes and failures"):
        metrics.metric_intervals(s, np.zeros_like(ok))
    with pytest.raises(ValueError, match="scores has NaN"):
        metrics.metric_intervals([1.0, np.nan], [True, False])
    with pytest.raises(ValueError, match="success has 1 entries; expected 2"):
        metrics.metric_intervals([1.0, 2.0], [True])
    with pytest.raises(ValueError, match="constant"):
        metrics.metric_intervals([1.0, 1.0, 1.0], [True, False, True])
    # Two per group: some resamples are all-equal (|ρ| counted 0), no NaN anywhere.
    got = metrics.metric_intervals([0.0, 1.0, 0.0, 1.0], [1, 1, 0, 0], n_resamples=400)
    assert all(np.isfinite(v).all() and 0.0 <= v[0] <= v[1] <= 1.0 for v in got.values())
    assert got["abs_spearman"][0] == 0.0


def test_auroc_difference_interval_is_paired():
    from sklearn.metrics import roc_auc_score

    from reconvla_ur5.reliability.metrics import auroc_difference_interval

    rng = np.random.default_rng(5)
    ok = np.arange(60) % 3 != 0
    good = rng.normal(np.where(ok, 0.0, 2.0))
    noise = rng.normal(size=60)
    diff, lo, hi = auroc_difference_interval(good, noise, ok)
    assert diff == pytest.approx(roc_auc_score(~ok, good) - roc_auc_score(~ok, noise))
    assert 0 < lo <= diff <= hi
    assert auroc_difference_interval(noise, good, ok)[2] < 0
    assert auroc_difference_interval(good, good, ok) == (0.0, 0.0, 0.0)
    # Paired: a score and a small perturbation of it differ by a narrow interval, far narrower
    # than the two separate AUC intervals' widths would suggest.
    d, lo2, hi2 = auroc_difference_interval(good, good + rng.normal(0, 0.01, 60), ok)
    lo_a, hi_a = metrics.auroc_interval(good, ok)
    assert hi2 - lo2 < 0.25 * (hi_a - lo_a)
    with pytest.raises(ValueError, match="expected 59"):
        auroc_difference_interval(good, noise[:-1], ok)
