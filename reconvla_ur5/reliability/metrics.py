"""Episode-level metrics of an uncertainty score against task success (EU-VLA and SAFE).

Every separability function takes ``scores`` (E,) — one aggregated uncertainty value per
episode, higher = more uncertain (see :func:`aggregate`) — and ``success`` (E,) bool, and
needs both outcomes present. Ranks use average ranks for ties throughout.

=================  =====================================================  =========
function           meaning                                                 good
=================  =====================================================  =========
``spearman``       Spearman ρ between score and success (0/1)              ρ → −1
``a12``            Vargha–Delaney A12 = P(U_succ > U_fail) + ½P(=)         low
``cliff_delta``    2·|A12 − 0.5| — Cliff's delta magnitude (the paper's    high
                   "Cohen's d")
``cohens_d``       (mean_fail − mean_succ) / pooled SD                     high
``auroc``          ROC-AUC, failure = positive class (= 1 − A12)           high
=================  =====================================================  =========

``auroc_interval`` gives a bootstrap interval of the AUC and ``metric_intervals`` the same
bootstrap's intervals of |ρ|, A12, d and AUC; ``wilson_interval`` the Wilson score interval of
a success rate; ``fisher_exact_p`` the two-sided Fisher exact test of two success rates from
independent trials. When two modes ran the same trials (trial i of A paired with trial i of
B), compare them with ``paired_counts`` → ``mcnemar_exact_p`` (``stratified_mcnemar_exact_p``
across tasks) instead. ``clustered_mean_interval`` is the interval of a mean over decisions
that come in episodes (cluster-robust standard error).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ._checks import boolean_vector, finite_vector

AGGREGATIONS = ("max", "mean", "final")
Z_95 = 1.959963984540054  # Φ⁻¹(0.975)


def _ranks(x: np.ndarray, axis=None) -> np.ndarray:
    """Average ranks (``scipy.stats.rankdata``). scipy.stats is imported here, not at the top:
    it takes 1.5–2 s to import, and most importers of this module (campaign specs, evaluation,
    calibration) only want ``AGGREGATIONS`` or ``wilson_interval``."""
    from scipy.stats import rankdata

    return rankdata(x, axis=axis)


def aggregate(step_scores, how: str) -> float:
    """One episode's per-step scores (T,) → one value by ``max`` | ``mean`` | ``final``;
    name ``how`` in every output that reports it."""
    s = finite_vector("step_scores", step_scores)
    if how == "max":
        return float(s.max())
    if how == "mean":
        return float(s.mean())
    if how == "final":
        return float(s[-1])
    raise ValueError(f"how must be one of {', '.join(AGGREGATIONS)}; got {how!r}")


def _groups(scores, success) -> tuple[np.ndarray, np.ndarray]:
    s = finite_vector("scores", scores)
    ok = boolean_vector("success", success, length=s.size)
    if ok.all() or not ok.any():
        raise ValueError(f"success must contain both successes and failures "
                         f"(got {int(ok.sum())} of {ok.size} successful)")
    return s, ok


def spearman(scores, success) -> float:
    """Spearman's ρ: the Pearson correlation of the average ranks of ``scores`` and
    ``success`` (also accepts any numeric second argument of equal length)."""
    x = finite_vector("scores", scores)
    y = finite_vector("success", np.asarray(success, dtype=np.float64), length=x.size)
    rx, ry = _ranks(x), _ranks(y)
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float(rx @ rx) * float(ry @ ry))
    if den == 0:
        raise ValueError("Spearman's rho is undefined: scores or success is constant")
    return float(rx @ ry) / den


def _u_success(s: np.ndarray, ok: np.ndarray) -> float:
    """Mann–Whitney U of the successful group: #(succ > fail) + ½#(=)."""
    r = _ranks(s)
    n1 = int(ok.sum())
    return float(r[ok].sum()) - n1 * (n1 + 1) / 2


def a12(scores, success) -> float:
    """Vargha–Delaney A12 = P(U_success > U_failure) + ½·P(U_success = U_failure).

    0.5 = no separation; low = successes score lower (less uncertain) than failures, which
    is what a good uncertainty score does.
    """
    s, ok = _groups(scores, success)
    return _u_success(s, ok) / (ok.sum() * (~ok).sum())


def cliff_delta(scores, success) -> float:
    """The paper's ``d = 2·|A12 − 0.5|``: this is the magnitude of Cliff's delta (the paper
    calls it Cohen's d; :func:`cohens_d` is the pooled-SD effect size). 0 = no separation,
    1 = complete separation."""
    return 2.0 * abs(a12(scores, success) - 0.5)


def cohens_d(scores, success) -> float:
    """Cohen's d = (mean_failure − mean_success) / pooled SD, with the pooled SD
    ``sqrt(((n_f−1)s_f² + (n_s−1)s_s²) / (n_f + n_s − 2))`` (sample variances, N − 1).
    Positive when failures score higher."""
    s, ok = _groups(scores, success)
    f, g = s[~ok], s[ok]
    nf, ng = f.size, g.size
    if nf + ng < 3:
        raise ValueError("Cohen's d needs at least 3 episodes (pooled SD has n − 2 dof)")
    ssq = (((f - f.mean()) ** 2).sum() + ((g - g.mean()) ** 2).sum()) / (nf + ng - 2)
    if ssq == 0:
        raise ValueError("Cohen's d is undefined: the pooled standard deviation is 0")
    return float((f.mean() - g.mean()) / math.sqrt(ssq))


def auroc(scores, success) -> float:
    """ROC-AUC of ``scores`` as a failure detector (failure = positive class); ties count ½.
    Equals ``1 − a12``."""
    s, ok = _groups(scores, success)
    n_s, n_f = int(ok.sum()), int((~ok).sum())
    return 1.0 - _u_success(s, ok) / (n_s * n_f)


def _bootstrap_options(confidence, n_resamples) -> int:
    """Checks ``confidence`` and ``n_resamples``; returns ``n_resamples`` as an int."""
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence!r}")
    if isinstance(n_resamples, bool) or int(n_resamples) != n_resamples or n_resamples < 100:
        raise ValueError(f"n_resamples must be an integer >= 100; got {n_resamples!r}")
    return int(n_resamples)


def _resampled_ranks(s: np.ndarray, ok: np.ndarray, n_resamples: int,
                     seed) -> tuple[np.ndarray, int, int]:
    """The stratified bootstrap shared by :func:`auroc_interval` and :func:`metric_intervals`
    (one helper, so both see the same draws for a seed): successes and failures resampled
    apart, each keeping its size. Returns the average ranks within each resample,
    ``(n_resamples, n_s + n_f)`` with the successes' columns first, and ``n_s, n_f``."""
    rng = np.random.default_rng(seed)
    g, f = s[ok], s[~ok]
    resampled = np.concatenate([g[rng.integers(0, g.size, size=(n_resamples, g.size))],
                                f[rng.integers(0, f.size, size=(n_resamples, f.size))]], axis=1)
    return _ranks(resampled, axis=1), g.size, f.size


def _percentile(x: np.ndarray, confidence) -> tuple[float, float]:
    lo, hi = np.quantile(x, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def auroc_interval(scores, success, *, confidence: float = 0.95, n_resamples: int = 2000,
                   seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of :func:`auroc`: successes and failures are resampled
    separately, each keeping its size (so every resample has both outcomes, and the design —
    how many trials succeeded — is held fixed). Deterministic for a given ``seed``."""
    s, ok = _groups(scores, success)
    n_resamples = _bootstrap_options(confidence, n_resamples)
    ranks, n_s, n_f = _resampled_ranks(s, ok, n_resamples, seed)
    u_success = ranks[:, :n_s].sum(axis=1) - n_s * (n_s + 1) / 2
    return _percentile(1.0 - u_success / (n_s * n_f), confidence)


def metric_intervals(scores, success, *, confidence: float = 0.95, n_resamples: int = 2000,
                     seed: int = 0) -> dict[str, tuple[float, float]]:
    """Percentile bootstrap intervals of ``abs_spearman`` (|ρ| of :func:`spearman`),
    ``a12``, ``cliff_delta`` (d) and ``auroc``, all from the resamples of
    :func:`auroc_interval` (same seed → same draws, and ``auroc`` equals its interval).

    Every metric is a function of each resample's ranks: U = rank sum of the successes −
    n_s(n_s+1)/2, A12 = U/(n_s·n_f), and, the success column being a fixed 0/1 design,
    |ρ| = d·√(n_s·n_f·n / (4·Σ(r − r̄)²)). A resample whose scores are all equal (possible
    only with tiny groups) counts as |ρ| = 0. Percentile intervals of |ρ| and d are pulled away
    from 0 when the true effect is near 0 and may then not contain the point estimate.
    """
    s, ok = _groups(scores, success)
    if np.all(s == s[0]):
        raise ValueError("Spearman's rho is undefined: scores or success is constant")
    n_resamples = _bootstrap_options(confidence, n_resamples)
    ranks, n_s, n_f = _resampled_ranks(s, ok, n_resamples, seed)
    n, pairs = n_s + n_f, n_s * n_f
    u_success = ranks[:, :n_s].sum(axis=1) - n_s * (n_s + 1) / 2
    a = u_success / pairs
    d = 2.0 * np.abs(a - 0.5)
    centred = ranks - (n + 1) / 2
    ss = np.einsum("ij,ij->i", centred, centred)
    scale = np.zeros_like(d)
    np.divide(pairs * n, 4.0 * ss, out=scale, where=ss > 0)
    return {"abs_spearman": _percentile(d * np.sqrt(scale), confidence),
            "a12": _percentile(a, confidence),
            "cliff_delta": _percentile(d, confidence),
            "auroc": _percentile(1.0 - u_success / pairs, confidence)}


def auroc_difference_interval(scores_a, scores_b, success, *, confidence: float = 0.95, n_resamples: int = 2000,
                              seed: int = 0) -> tuple[float, float, float]:
    """``auroc(a) − auroc(b)`` of two scores of the same episodes and its paired percentile
    bootstrap interval: each resample draws episodes (successes and failures apart, as
    :func:`auroc_interval`) and scores both methods on them, so the interval carries the two
    scores' correlation. Returns ``(difference, lo, hi)``."""
    a, ok = _groups(scores_a, success)
    b, _ = _groups(scores_b, success)  # the same ``success``: the same episodes
    n_resamples = _bootstrap_options(confidence, n_resamples)
    rng = np.random.default_rng(seed)
    g, f = np.flatnonzero(ok), np.flatnonzero(~ok)
    idx = np.concatenate([g[rng.integers(0, g.size, size=(n_resamples, g.size))],
                          f[rng.integers(0, f.size, size=(n_resamples, f.size))]], axis=1)

    def auc(x: np.ndarray) -> np.ndarray:
        u = _ranks(x[idx], axis=1)[:, :g.size].sum(axis=1) - g.size * (g.size + 1) / 2
        return 1.0 - u / (g.size * f.size)

    return (auroc(a, ok) - auroc(b, ok), *_percentile(auc(a) - auc(b), confidence))


def _counts(successes, n) -> tuple[int, int]:
    """``(successes, n)`` as ints, checked: integers, ``n >= 1``, ``0 <= successes <= n``."""
    if isinstance(successes, bool) or isinstance(n, bool) or int(successes) != successes \
            or int(n) != n:
        raise ValueError(f"successes and n must be integers; got {successes!r}, {n!r}")
    k, n = int(successes), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need n >= 1 and 0 <= successes <= n; got successes={k}, n={n}")
    return k, n


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval (no continuity correction) for ``successes`` out of ``n``;
    ``z`` = 1.96 gives 95 %. Returns ``(low, high)`` within [0, 1]."""
    k, n = _counts(successes, n)
    z = float(z)
    if not (np.isfinite(z) and z > 0):
        raise ValueError(f"z must be a positive finite number; got {z}")
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2) / (1 + z2n)
    half = z / (1 + z2n) * math.sqrt(p * (1 - p) / n + z2n / (4 * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact_p(successes_a: int, n_a: int, successes_b: int, n_b: int) -> float:
    """Two-sided Fisher exact test that two success rates are equal (scipy's, on the 2×2
    table of successes and failures)."""
    from scipy.stats import fisher_exact

    (ka, na), (kb, nb) = _counts(successes_a, n_a), _counts(successes_b, n_b)
    table = [[ka, na - ka], [kb, nb - kb]]
    return float(fisher_exact(table, alternative="two-sided").pvalue)


def paired_counts(a, b) -> tuple[int, int, int, int]:
    """Paired outcomes of two modes on the same trials (``a[i]``, ``b[i]``: trial i of mode
    A and of mode B) → ``(n11, n10, n01, n00)``: both succeeded, only A, only B, neither.
    ``n10`` and ``n01`` are the discordant counts that :func:`mcnemar_exact_p` tests."""
    x = boolean_vector("a", a)
    y = boolean_vector("b", b, length=x.size)
    if x.size == 0:
        raise ValueError("a and b need at least one paired trial; got none")
    n11, n10, n01 = int((x & y).sum()), int((x & ~y).sum()), int((~x & y).sum())
    return n11, n10, n01, x.size - n11 - n10 - n01


def _discordant(b, c) -> tuple[int, int]:
    """``(b, c)`` as ints, checked: non-negative integers."""
    try:
        ok = not isinstance(b, bool) and not isinstance(c, bool) and int(b) == b \
            and int(c) == c and b >= 0 and c >= 0
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"discordant counts b and c must be non-negative integers; "
                         f"got {b!r}, {c!r}")
    return int(b), int(c)


def _two_sided_half_binomial(b: int, c: int) -> float:
    """``min(1, 2·P(X ≤ min(b, c)))`` for X ~ Binomial(b + c, ½); 1.0 when b + c = 0."""
    from scipy.stats import binom

    if b + c == 0:
        return 1.0
    return float(min(1.0, 2.0 * binom.cdf(min(b, c), b + c, 0.5)))


def mcnemar_exact_p(b: int, c: int) -> float:
    """Two-sided exact McNemar test of two modes run on the same trials, from the discordant
    counts ``b`` (A succeeded, B failed) and ``c`` (the reverse): given b + c, b ~
    Binomial(b + c, ½) under no difference. Concordant pairs carry no information about
    the difference, which is why this is more powerful than :func:`fisher_exact_p` on paired
    data (and Fisher's independence assumption does not hold there)."""
    return _two_sided_half_binomial(*_discordant(b, c))


def stratified_mcnemar_exact_p(strata: Sequence[tuple[int, int]]) -> float:
    """Exact test of no paired difference across strata (tasks), from one ``(b, c)`` per
    stratum. Conditioning on each stratum's discordant total, every discordant pair is
    A-favouring with probability ½ under H0 whatever its stratum, so Σb ~ Binomial(Σ(b+c), ½)
    exactly; two-sided as in :func:`mcnemar_exact_p`. This is the exact version of the
    Cochran–Mantel–Haenszel test for matched pairs (CMH over the per-pair 2×2 tables is
    McNemar's statistic on the pooled counts, (B − C)²/(B + C)). It tests for a common
    direction: opposite effects in different tasks cancel."""
    pairs = list(strata)
    if not pairs:
        raise ValueError("strata needs at least one (b, c) pair; got none")
    total_b = total_c = 0
    for i, pair in enumerate(pairs):
        if np.ndim(pair) != 1 or len(pair) != 2:
            raise ValueError(f"strata[{i}] must be a (b, c) pair; got {pair!r}")
        b, c = _discordant(*pair)
        total_b, total_c = total_b + b, total_c + c
    return _two_sided_half_binomial(total_b, total_c)


def clustered_mean_interval(values, clusters, confidence: float = 0.95, *,
                            clip: bool = False) -> tuple[float, float, float]:
    """``(mean, low, high)`` of per-observation ``values`` (e.g. 0/1 coverage of decisions)
    whose observations come in ``clusters`` (e.g. episode ids): decisions within an episode
    are correlated, so the naive SE (n independent draws) is too small.

    The SE is the cluster-robust (CRV1) sandwich of the intercept-only OLS, exactly as
    statsmodels' ``OLS(y, 1).fit(cov_type="cluster")``: Var = G/(G−1)·(N−1)/(N−k)·Σ_g e_g²/N²
    with e_g the sum of residuals in cluster g and k = 1 (so the second factor is 1); with
    the normal quantile, statsmodels' default ``use_t=False`` (``use_t=True`` would use t with
    G − 1 dof, slightly wider for few clusters). ``clip`` clips the bounds to [0, 1].
    """
    y = finite_vector("values", values)
    g = np.asarray(clusters)
    if g.ndim != 1:
        raise ValueError(f"clusters must be a 1-D array of labels; got shape {g.shape}")
    if g.shape[0] != y.size:
        raise ValueError(f"clusters has {g.shape[0]} entries; expected {y.size}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence!r}")
    _, group = np.unique(g, return_inverse=True)
    n_groups = int(group.max()) + 1
    if n_groups < 2:
        raise ValueError(f"clustered_mean_interval needs at least 2 clusters; got {n_groups}")
    from scipy.stats import norm

    n = y.size
    mean = float(y.mean())
    e_g = np.bincount(group.ravel(), weights=y - mean, minlength=n_groups)
    se = math.sqrt(n_groups / (n_groups - 1) * float(e_g @ e_g)) / n
    half = float(norm.ppf((1 + float(confidence)) / 2)) * se
    lo, hi = mean - half, mean + half
    if clip:
        lo, hi = max(0.0, lo), min(1.0, hi)
    return mean, lo, hi


def episode_metrics(scores, success) -> dict[str, float]:
    """All separability metrics at once: ``spearman``, ``a12``, ``cliff_delta``,
    ``cohens_d``, ``auroc`` (``spearman`` is NaN when the scores are constant, ``cohens_d``
    when its pooled SD is 0: undefined there, while the rank metrics are not)."""
    out = {"a12": a12(scores, success), "cliff_delta": cliff_delta(scores, success),
           "auroc": auroc(scores, success)}
    for name, metric in (("spearman", spearman), ("cohens_d", cohens_d)):
        try:
            out[name] = metric(scores, success)
        except ValueError:
            out[name] = float("nan")
    return out
