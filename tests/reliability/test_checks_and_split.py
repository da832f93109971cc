"""Input validation shared by the reliability layer, and the episode split, on known answers.

Every check is a one-line ``ValueError`` naming the argument; what passes comes back in the
documented form (dtype, shape, contiguity). The split's set sizes follow the largest-remainder
rule, worked by hand below.
"""

import numpy as np
import pytest

from reconvla_ur5.reliability._checks import (
    boolean_vector,
    finite_matrix,
    finite_vector,
    probability,
)
from reconvla_ur5.reliability.split import split_by_episode


def test_finite_matrix_returns_a_contiguous_array_of_the_asked_dtype():
    x = np.arange(12, dtype=np.int64).reshape(3, 4)[:, ::-1]  # a non-contiguous view
    a = finite_matrix("X", x, width=4)
    assert a.dtype == np.float64 and a.flags["C_CONTIGUOUS"] and a.shape == (3, 4)
    np.testing.assert_array_equal(a, [[3, 2, 1, 0], [7, 6, 5, 4], [11, 10, 9, 8]])
    assert finite_matrix("X", x, dtype=np.float32).dtype == np.float32
    assert finite_matrix("X", np.ones((2, 3)), min_rows=2).shape == (2, 3)  # min_rows is inclusive


@pytest.mark.parametrize("x, kw, message", [
    (np.ones(3), {}, r"^X must be a 2-D array \(n, features\); got shape \(3,\)$"),
    (np.ones((2, 3)), {"width": 4}, r"^X has 3 features per row; expected 4$"),
    (np.ones((2, 3)), {"min_rows": 3}, r"^X needs at least 3 rows; got 2$"),
    (np.zeros((0, 3)), {}, r"^X needs at least 1 rows; got 0$"),
    (np.array([["a", "b"]]), {}, r"^X must hold real numbers; got dtype <U1$"),
    (np.ones((2, 2), dtype=complex), {}, r"^X must hold real numbers; got dtype complex128$"),
])
def test_finite_matrix_refuses_bad_shapes_and_types(x, kw, message):
    with pytest.raises(ValueError, match=message):
        finite_matrix("X", x, **kw)


def test_finite_matrix_names_the_first_non_finite_rows():
    x = np.zeros((10, 2))
    x[[1, 3], 0] = np.nan
    with pytest.raises(ValueError, match=r"^X has NaN or infinite values in rows \[1, 3\]$"):
        finite_matrix("X", x)
    x[[4, 5, 6, 8, 9], 1] = np.inf  # seven bad rows: the first five shown, then a count
    with pytest.raises(ValueError, match=r"rows \[1, 3, 4, 5, 6\] and 2 more$"):
        finite_matrix("X", x)
    x = np.zeros((6, 2))
    x[:5, 0] = -np.inf  # exactly five: no "more"
    with pytest.raises(ValueError, match=r"rows \[0, 1, 2, 3, 4\]$"):
        finite_matrix("X", x)


def test_finite_vector_accepts_numbers_and_booleans_as_float64():
    a = finite_vector("d", np.array([1, 2, 3], dtype=np.int32), length=3)
    assert a.dtype == np.float64 and a.tolist() == [1.0, 2.0, 3.0]
    assert finite_vector("d", np.array([True, False])).tolist() == [1.0, 0.0]
    assert finite_vector("d", [0.5, 0.25], min_len=2).tolist() == [0.5, 0.25]


@pytest.mark.parametrize("x, kw, message", [
    (np.ones((2, 2)), {}, r"^d must be a 1-D array; got shape \(2, 2\)$"),
    (np.ones(3), {"length": 4}, r"^d has 3 entries; expected 4$"),
    (np.ones(2), {"min_len": 3}, r"^d needs at least 3 entries; got 2$"),
    ([], {}, r"^d needs at least 1 entries; got 0$"),
    (np.array(["x"]), {}, r"^d must hold real numbers; got dtype <U1$"),
    ([0.0, np.nan, 1.0, np.inf], {}, r"^d has NaN or infinite values at indices \[1, 3\]$"),
])
def test_finite_vector_refuses_bad_input(x, kw, message):
    with pytest.raises(ValueError, match=message):
        finite_vector("d", x, **kw)


def test_boolean_vector_accepts_booleans_and_zero_one():
    assert boolean_vector("failed", [True, False]).tolist() == [True, False]
    out = boolean_vector("failed", np.array([0, 1, 1]), length=3)
    assert out.dtype == np.bool_ and out.tolist() == [False, True, True]


@pytest.mark.parametrize("x, kw, message", [
    (np.zeros((2, 2), dtype=bool), {}, r"^failed must be a 1-D array of booleans; got shape \(2, 2\)$"),
    ([True, False], {"length": 3}, r"^failed has 2 entries; expected 3$"),
    ([0, 2, 1, 1], {}, r"^failed must hold booleans \(or 0/1\); got values like \[0, 2, 1\]$"),
    (np.array(["a"]), {}, r"^failed must hold booleans"),
])
def test_boolean_vector_refuses_other_values(x, kw, message):
    with pytest.raises(ValueError, match=message):
        boolean_vector("failed", x, **kw)


@pytest.mark.parametrize("p, open_low, open_high, ok", [
    (0.5, True, True, True), (0.0, True, True, False), (1.0, True, True, False),
    (0.0, False, True, True), (1.0, True, False, True), (1.0, False, True, False),
    (-1e-12, False, False, False), (1 + 1e-12, False, False, False), (float("nan"), False, False, False),
    (float("inf"), False, False, False),
])
def test_probability_bounds_open_and_closed(p, open_low, open_high, ok):
    if ok:
        assert probability("alpha", p, open_low=open_low, open_high=open_high) == p
    else:
        lo, hi = "(" if open_low else "[", ")" if open_high else "]"
        with pytest.raises(ValueError, match=rf"^alpha must lie in \{lo}0, 1\{hi}; got "):
            probability("alpha", p, open_low=open_low, open_high=open_high)


@pytest.mark.parametrize("n_episodes, fractions, sizes", [
    (10, (0.6, 0.2, 0.2), (6, 2, 2)),  # exact
    (7, (0.5, 0.25, 0.25), (3, 2, 2)),  # 3.5, 1.75, 1.75: the two largest remainders get one more each
    (7, (0.25, 0.25, 0.5), (2, 2, 3)),  # ... whatever their position
    (6, (0.25, 0.75), (2, 4)),  # 1.5, 4.5: equal remainders, the first in order gets it
    (3, (1.0,), (3,)),
])
def test_split_sizes_follow_the_largest_remainder_rule(n_episodes, fractions, sizes):
    ids = np.repeat([f"ep{i}" for i in range(n_episodes)], 4)  # string ids, 4 frames each
    parts = split_by_episode(ids, fractions, seed=0)
    assert tuple(len(set(ids[p])) for p in parts) == sizes
    assert all(len(p) == 4 * n for p, n in zip(parts, sizes))
    assert sorted(np.concatenate(parts).tolist()) == list(range(ids.size))  # a partition of the frames
    assert all((np.diff(p) > 0).all() for p in parts)  # each sorted


def test_split_shuffles_episodes_by_the_seed():
    ids = np.repeat(np.arange(20), 3)
    firsts = {tuple(np.unique(ids[split_by_episode(ids, (0.5, 0.5), seed=s)[0]])) for s in range(10)}
    assert len(firsts) > 5  # not a fixed assignment
    first = split_by_episode(ids, (0.5, 0.5), seed=3)[0]
    assert np.array_equal(first, split_by_episode(ids, (0.5, 0.5), seed=3)[0])


@pytest.mark.parametrize("ids, fractions, message", [
    ([], (1.0,), r"^episode_ids must be a non-empty 1-D array; got shape \(0,\)$"),
    ([[1, 2]], (1.0,), r"^episode_ids must be a non-empty 1-D array; got shape \(1, 2\)$"),
    ([1, 2], (), r"^fractions must be positive numbers; got \[\]$"),
    ([1, 2], (0.5, 0.0, 0.5), r"^fractions must be positive numbers"),
    ([1, 2], (0.5, float("nan")), r"^fractions must be positive numbers"),
    ([1, 2], (0.5, 0.6), r"^fractions must sum to 1; got \[0.5, 0.6\] \(sum 1.1\)$"),
    ([1, 2], (0.5, 0.5 - 1e-8), r"^fractions must sum to 1"),
    ([1, 1, 2], (0.4, 0.3, 0.3), r"^2 episode\(s\) cannot fill 3 sets with fractions \[0.4, 0.3, 0.3\]"),
])
def test_split_refuses_bad_input(ids, fractions, message):
    with pytest.raises(ValueError, match=message):
        split_by_episode(ids, fractions, seed=0)


def test_split_tolerates_rounding_in_the_fractions():
    parts = split_by_episode(np.arange(3), (1 / 3, 1 / 3, 1 / 3 + 5e-10), seed=0)
    assert [len(p) for p in parts] == [1, 1, 1]


def test_tied_remainders_go_to_the_first_sets_among_many():
    # Weights /43 over 21 episodes: weight 3 → 1.465 (floor 1), 2 → 0.977, 1 → 0.488. Fifteen
    # extras: the eleven weight-2 sets, the three weight-1 sets, then the first weight-3 set in
    # order (index 4). Beyond 16 sets numpy's default sort is not stable and hands it elsewhere.
    w = np.array([1, 2, 2, 2, 3, 2, 2, 3, 3, 2, 1, 3, 2, 3, 2, 2, 1, 2, 2, 3])
    parts = split_by_episode(np.arange(21), w / w.sum(), seed=0)
    assert [len(p) for p in parts] == [1, 1, 1, 1, 2] + [1] * 15


def test_fractions_may_be_any_real_numbers():
    from fractions import Fraction

    parts = split_by_episode(np.arange(4), (Fraction(1, 4), Fraction(3, 4)), seed=0)
    assert [len(p) for p in parts] == [1, 3]
