"""The synthetic CQR data against its documented law, checked with scipy's half-normal.

``d = σ(x)·|ε|`` with ``σ(x) = 0.02 + 0.05·exp(0.6·x₀)`` (reliability/synthetic.py's
docstring): at a fixed ``x₀`` the error is half-normal with that scale, whatever the other
features are. The expected scales below are computed from the documented constants, not
from the module.
"""

import math

import numpy as np
import pytest
from scipy import stats

from reconvla_ur5.reliability.synthetic import heteroscedastic_data, true_quantile


def _documented_scale(x0: float) -> float:
    return 0.02 + 0.05 * math.exp(0.6 * x0)


def test_features_are_standard_normal_float32():
    x, d = heteroscedastic_data(4000, 5, np.random.default_rng(0))
    assert x.dtype == np.float32 and x.shape == (4000, 5) and d.shape == (4000,)
    assert stats.kstest(x.ravel(), "norm").pvalue > 1e-3 and (d >= 0).all()


@pytest.mark.parametrize("x0", [-1.5, 0.0, 1.0])
def test_the_error_at_fixed_x0_is_half_normal_with_the_documented_scale(x0):
    rng = np.random.default_rng(1)
    x, d = heteroscedastic_data(200_000, 3, rng)
    near = np.abs(x[:, 0] - x0) < 0.02  # σ varies by < 2 % across the bin
    scale = _documented_scale(x0)
    # KS against HalfNorm(scale), and the maximum-likelihood scale within 3 %
    assert stats.kstest(d[near], stats.halfnorm(scale=scale).cdf).pvalue > 1e-3
    assert np.sqrt(np.mean(d[near] ** 2)) == pytest.approx(scale, rel=0.03)


def test_the_other_features_do_not_change_the_error():
    x, d = heteroscedastic_data(200_000, 3, np.random.default_rng(2))
    near = np.abs(x[:, 0]) < 0.05
    lo, hi = d[near & (x[:, 1] < -0.5)], d[near & (x[:, 1] > 0.5)]
    assert stats.ks_2samp(lo, hi).pvalue > 1e-3


@pytest.mark.parametrize("tau", [0.5, 0.9, 0.99])
def test_true_quantile_is_the_documented_half_normal_quantile(tau):
    x = np.array([[-1.0, 3.0], [0.0, -2.0], [2.0, 0.0]], np.float32)
    expected = [_documented_scale(v) * stats.halfnorm.ppf(tau) for v in (-1.0, 0.0, 2.0)]
    np.testing.assert_allclose(true_quantile(x, tau), expected, rtol=1e-6)
