"""Candidate selection: each mode, and that non-finite candidates are never chosen."""

import numpy as np
import pytest
from scipy.stats import chisquare

from reconvla_ur5.reliability import select


def _chunks(k=5, h=4, seed=0):
    return np.random.default_rng(seed).normal(size=(k, h, 7))


def test_modes():
    a = _chunks()
    chunk, i = select(a, None, "default")
    assert i == 0 and np.array_equal(chunk, a[0])
    chunk, i = select(a, None, "mean")
    assert i is None and np.allclose(chunk, a.mean(axis=0))
    scores = np.array([0.5, 0.2, 0.9, 0.2, 0.4])
    chunk, i = select(a, scores, "cqr")
    assert i == 1 and np.array_equal(chunk, a[1])  # tie with 3 → lowest index


def test_cqr_picks_the_brute_force_argmin():
    # Against a plain loop over the inputs: the first valid candidate with the smallest finite
    # score (scores rounded to tenths, so ties are frequent; some chunks or scores non-finite).
    rng = np.random.default_rng(1)
    for _ in range(300):
        a = rng.normal(size=(6, 2, 7))
        s = np.round(rng.uniform(0, 1, 6), 1)
        a[rng.random(6) < 0.2, 0, 0] = np.nan
        s[rng.random(6) < 0.2] = rng.choice([np.nan, np.inf, -np.inf])
        ok = [j for j in range(6) if np.isfinite(a[j]).all() and np.isfinite(s[j])]
        if not ok:
            continue
        best = ok[0]
        for j in ok:
            if s[j] < s[best]:
                best = j
        chunk, i = select(a, s, "cqr")
        assert i == best and np.array_equal(chunk, a[best])


def _random_picks(a, n=4000, scores=None):
    return np.array([select(a, scores, "random", np.random.default_rng(s))[1] for s in range(n)])


def test_random_is_uniform_over_the_valid_candidates_and_ignores_scores():
    # Over 4000 seeds each of the K candidates is picked about 1/K of the time: a chi-square
    # test at alpha = 0.001 (deterministic seeds, so it either always passes or always fails;
    # a pick biased by 10 points, or one candidate never picked, fails it).
    a = _chunks()
    picks = _random_picks(a)
    counts = np.bincount(picks, minlength=5)
    assert counts.size == 5 and chisquare(counts).pvalue > 1e-3, counts
    # A seeded generator reproduces the pick, and scores play no part in it.
    again = _random_picks(a, 200, scores=np.array([0.0, 9.0, 9.0, 9.0, 9.0]))
    assert np.array_equal(again, picks[:200])
    # With candidate 1 invalid: uniform over the other four, 1 never.
    a[1, 0, 0] = np.inf
    counts = np.bincount(_random_picks(a), minlength=5)
    assert counts[1] == 0 and chisquare(counts[[0, 2, 3, 4]]).pvalue > 1e-3, counts


def test_chunk_is_a_copy():
    a = _chunks()
    chunk, _ = select(a, None, "default")
    chunk[:] = 0
    assert not np.all(a[0] == 0)


def test_non_finite_candidates_are_never_chosen():
    a = _chunks()
    a[1, 2, 3] = np.nan
    scores = np.array([0.5, 0.1, 0.9, np.nan, 0.4])  # best score on the NaN chunk; 3 NaN
    assert select(a, scores, "cqr")[1] == 4
    assert np.allclose(select(a, None, "mean")[0], a[[0, 2, 3, 4]].mean(axis=0))
    for s in range(30):
        assert select(a, None, "random", np.random.default_rng(s))[1] != 1
    a[:, 0, 0] = np.inf
    for mode in ("default", "mean"):
        with pytest.raises(ValueError, match="hold the arm"):
            select(a, None, mode)
    with pytest.raises(ValueError, match="hold the arm"):
        select(a, np.zeros(5), "cqr")
    b = _chunks()
    b[0, 0, 6] = np.nan
    with pytest.raises(ValueError, match="candidate 0 has NaN"):
        select(b, None, "default")


def test_bad_shapes_and_modes():
    a = _chunks()
    with pytest.raises(ValueError, match=r"shape \(K, H, 7\)"):
        select(a[..., :6], None, "default")
    with pytest.raises(ValueError, match=r"scores must have shape \(5,\)"):
        select(a, np.zeros(4), "cqr")
    with pytest.raises(ValueError, match="needs scores"):
        select(a, None, "cqr")
    with pytest.raises(ValueError, match="needs rng"):
        select(a, None, "random")
    with pytest.raises(ValueError, match="mode must be one of default, random, mean, cqr"):
        select(a, None, "best")
