"""``select``'s input contract: shapes, the smallest valid problem, dtypes of what it returns."""

from fractions import Fraction

import numpy as np
import pytest

from reconvla_ur5.reliability import MODES, select

SHAPE_ERROR = r"^actions must have shape \(K, H, 7\) with K, H >= 1; got "


@pytest.mark.parametrize("mode", MODES)
def test_one_candidate_of_one_step_is_enough(mode):
    a = np.arange(7.0).reshape(1, 1, 7)
    chunk, index = select(a, [0.3], mode, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(chunk, a[0])
    assert index == (None if mode == "mean" else 0)


@pytest.mark.parametrize("shape", [(0, 3, 7), (2, 0, 7), (0, 0, 7), (2, 3, 6), (3, 7), (2, 3, 7, 1)])
@pytest.mark.parametrize("mode", MODES)
def test_other_shapes_are_refused_by_name(shape, mode):
    with pytest.raises(ValueError, match=SHAPE_ERROR + rf"\({', '.join(map(str, shape))},?\)$"):
        select(np.zeros(shape), np.zeros(shape[0] if len(shape) == 3 else 2), mode, rng=np.random.default_rng(0))


@pytest.mark.parametrize("mode", MODES)
def test_integer_actions_come_back_as_float64(mode):
    a = np.arange(2 * 3 * 7).reshape(2, 3, 7)  # int64
    chunk, _ = select(a, [1, 0], mode, rng=np.random.default_rng(0))
    assert chunk.dtype == np.float64


def test_scores_may_be_any_real_numbers():
    a = np.zeros((3, 2, 7))
    assert select(a, [Fraction(1, 2), Fraction(1, 3), Fraction(2, 3)], "cqr")[1] == 1
