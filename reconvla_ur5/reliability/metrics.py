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

``auroc_interval`` gives a bootstrap interval of the AUC; ``wilson_interval`` the Wilson
score interval of a success rate; ``fisher_exact_p`` the two-sided Fisher exact test of two
success rates.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import rankdata

from ._checks import boolean_vector, finite_vector

AGGREGATIONS = ("max", "mean", "final")
Z_95 = 1.959963984540054  # Φ⁻¹(0.975)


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
    rx, ry = rankdata(x), rankdata(y)
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float(rx @ rx) * float(ry @ ry))
    if den == 0:
        raise ValueError("Spearman's rho is undefined: scores or success is constant")
    return float(rx @ ry) / den


def _u_success(s: np.ndarray, ok: np.ndarray) -> float:
    """Mann–Whitney U of the successful group: #(succ > fail) + ½#(=)."""
    r = rankdata(s)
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


def auroc_interval(scores, success, *, confidence: float = 0.95, n_resamples: int = 2000,
                   seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of :func:`auroc`: successes and failures are resampled
    separately, each keeping its size (so every resample has both outcomes, and the design —
    how many trials succeeded — is held fixed). Deterministic for a given ``seed``."""
    s, ok = _groups(scores, success)
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence!r}")
    if isinstance(n_resamples, bool) or int(n_resamples) != n_resamples or n_resamples < 100:
        raise ValueError(f"n_resamples must be an integer >= 100; got {n_resamples!r}")
    rng = np.random.default_rng(seed)
    g, f = s[ok], s[~ok]
    resampled = np.concatenate([g[rng.integers(0, g.size, size=(int(n_resamples), g.size))],
                                f[rng.integers(0, f.size, size=(int(n_resamples), f.size))]], axis=1)
    u_success = rankdata(resampled, axis=1)[:, :g.size].sum(axis=1) - g.size * (g.size + 1) / 2
    auc = 1.0 - u_success / (g.size * f.size)
    lo, hi = np.quantile(auc, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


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


def episode_metrics(scores, success) -> dict[str, float]:
    """All separability metrics at once: ``spearman``, ``a12``, ``cliff_delta``,
    ``cohens_d``, ``auroc`` (``cohens_d`` is NaN when its pooled SD is 0)."""
    out = {"spearman": spearman(scores, success), "a12": a12(scores, success),
           "cliff_delta": cliff_delta(scores, success), "auroc": auroc(scores, success)}
    try:
        out["cohens_d"] = cohens_d(scores, success)
    except ValueError:
        out["cohens_d"] = float("nan")
    return out
