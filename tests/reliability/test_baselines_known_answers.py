"""EU-VLA action instability on hand-worked windows: the default and smallest ``window``,
``dims`` in the series, the first defined row of the series, and the argument named in errors.

A zigzag 0, 1, 0, 1, … has |Δ| = 1, |Δ²| = 2, |Δ³| = 4, so A-PI = A-VI = A-AI = 1 on every
window of it with at least 4 rows."""

import numpy as np
import pytest

from reconvla_ur5.reliability import baselines

ONES = (1.0, 1.0, 1.0)


def _zigzag(rows, noise_seed=0):
    """(rows, 7): column 0 zigzags, the other six are noise (left out by ``dims=[0]``)."""
    a = np.random.default_rng(noise_seed).normal(size=(rows, 7))
    a[:, 0] = np.arange(rows) % 2
    return a


def _values(v):
    return v.a_pi, v.a_vi, v.a_ai


def test_default_window_is_the_last_8_rows():
    # 4 wild rows, then 8 zigzag rows: the default window sees only the zigzag.
    a = _zigzag(12)
    a[:4, 0] = 1e3
    assert _values(baselines.action_instability(a, dims=[0])) == ONES
    series = baselines.action_instability_series(a, dims=[0])
    assert tuple(series[11]) == ONES
    # One row more (window 9) would reach the jump from 1e3 to 0.
    assert _values(baselines.action_instability(a, window=9, dims=[0]))[0] > 100


def test_smallest_window_of_4_is_accepted():
    a = _zigzag(6)
    a[:2, 0] = 1e3  # outside the last 4 rows
    assert _values(baselines.action_instability(a, window=4, dims=[0])) == ONES
    series = baselines.action_instability_series(a, window=4, dims=[0])
    assert tuple(series[5]) == ONES and series[4, 0] > 100  # rows 1…4 include a wild row


def test_series_selects_dims_and_is_defined_from_the_fourth_row():
    a = _zigzag(10)
    series = baselines.action_instability_series(a, window=5, dims=[0])
    assert np.isnan(series[:3]).all()
    # Row 3 uses rows 0…3 (the window is cut at the first row), row 4 rows 0…4, and so on.
    np.testing.assert_array_equal(series[3:], np.ones((7, 3)))


@pytest.mark.parametrize("actions, message", [
    (np.full((5, 7), np.nan), "executed_actions has NaN"),
    (np.zeros((3, 7)), "executed_actions needs at least 4 rows"),
])
def test_errors_name_executed_actions(actions, message):
    with pytest.raises(ValueError, match=message):
        baselines.action_instability(actions)
