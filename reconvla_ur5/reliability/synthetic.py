"""Synthetic data whose answers are known, for CQR and SMD (``reconvla-ur5 stats-demo``).

CQR: features ``x ~ N(0, I)``; the action error is half-normal with a scale that depends on
the first feature, ``d = σ(x)·|ε|``, ``σ(x) = 0.02 + 0.05·exp(0.6·x₀)`` (metres), so its true
τ-quantile is ``σ(x)·Φ⁻¹((1 + τ)/2)``. The demo fits, calibrates on separate data, and prints
the empirical coverage of the calibrated bound on fresh data against the target ``1 − α``.

SMD: expert states from a Gaussian with a random covariance; prints the 0.99-quantile
threshold from calibration states, the share of fresh nominal states it flags, and one
outlier it flags.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import norm


def error_scale(x: np.ndarray) -> np.ndarray:
    """σ(x) of the synthetic heteroscedastic action error."""
    return 0.02 + 0.05 * np.exp(0.6 * x[:, 0])


def heteroscedastic_data(n: int, width: int, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``X`` (n, width) float32 and the error ``d`` (n,) with known conditional quantiles."""
    x = rng.standard_normal((n, width)).astype(np.float32)
    return x, error_scale(x) * np.abs(rng.standard_normal(n))


def true_quantile(x: np.ndarray, tau: float) -> np.ndarray:
    """The exact τ-quantile of ``d`` given ``x``."""
    return error_scale(x) * norm.ppf((1.0 + tau) / 2.0)
