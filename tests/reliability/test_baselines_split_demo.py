"""EU-VLA action instability, episode splits, and the stats-demo command."""

import re

import numpy as np
import pytest
from scipy.stats import chi2, norm

from reconvla_ur5.jobs.stats_demo import main as demo_main
from reconvla_ur5.reliability import baselines, split_by_episode


def test_action_instability_by_hand():
    # Component 0 zigzags 0, 1, 0, 1, 0: Δ = ±1 (4), Δ² = ∓2 (3), Δ³ = ±4 (2); component 1 is
    # 0, 0, 0, 0, 3: Δ = 0, 0, 0, 3, Δ² = 0, 0, 3, Δ³ = 0, 3. Over both components:
    # A-PI = (4 + 3) / 8, A-VI = (6 + 3) / 6 / 2, A-AI = (8 + 3) / 4 / 4.
    a = np.zeros((5, 7))
    a[:, 0] = [0, 1, 0, 1, 0]
    a[:, 1] = [0, 0, 0, 0, 3]
    v = baselines.action_instability(a, dims=[0, 1])
    assert (v.a_pi, v.a_vi, v.a_ai) == pytest.approx((7 / 8, 3 / 4, 11 / 16))
    assert v.as_dict() == {"A-PI": v.a_pi, "A-VI": v.a_vi, "A-AI": v.a_ai}
    # The zigzag alone gives 1 for all three; over all 7 components (6 of them constant) 1/7.
    assert baselines.action_instability(a, dims=[0]) == baselines.ActionInstability(1.0, 1.0, 1.0)
    only = a.copy()
    only[:, 1] = 0
    assert baselines.action_instability(only).as_dict() == pytest.approx({"A-PI": 1 / 7, "A-VI": 1 / 7, "A-AI": 1 / 7})
    # Only the last ``window`` rows count: rows before them change nothing.
    wild = np.vstack([np.full((3, 7), 1e3), a])
    assert baselines.action_instability(wild, window=5, dims=[0, 1]) == v
    # A cubic: Δ³(t³) = 6 everywhere → A-AI = 6 / 4 on that component.
    t = np.arange(10.0)
    cubic = np.zeros((10, 7))
    cubic[:, 0] = t ** 3
    assert baselines.action_instability(cubic, dims=[0]).a_ai == pytest.approx(1.5)
    const = baselines.action_instability(np.ones((5, 7)))
    assert (const.a_pi, const.a_vi, const.a_ai) == (0.0, 0.0, 0.0)


def test_action_instability_series_and_errors():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 7))
    series = baselines.action_instability_series(a, window=8)
    assert series.shape == (20, 3) and np.isnan(series[:3]).all()
    v = baselines.action_instability(a[:12], window=8)
    np.testing.assert_allclose(series[11], [v.a_pi, v.a_vi, v.a_ai])
    with pytest.raises(ValueError, match="at least 4 rows"):
        baselines.action_instability(a[:3])
    with pytest.raises(ValueError, match="window must be an integer >= 4"):
        baselines.action_instability(a, window=3)


def test_split_by_episode_keeps_episodes_whole():
    ids = np.repeat([f"ep{i:02d}" for i in range(20)], np.arange(1, 21))
    parts = split_by_episode(ids, (0.6, 0.2, 0.2), seed=3)
    assert [len(set(ids[p])) for p in parts] == [12, 4, 4]
    joined = np.sort(np.concatenate(parts))
    np.testing.assert_array_equal(joined, np.arange(ids.size))
    assert not set(ids[parts[0]]) & set(ids[parts[1]])
    again = split_by_episode(ids, (0.6, 0.2, 0.2), seed=3)
    assert all(np.array_equal(p, q) for p, q in zip(parts, again))
    other = split_by_episode(ids, (0.6, 0.2, 0.2), seed=4)
    assert not np.array_equal(parts[1], other[1])
    with pytest.raises(ValueError, match="fractions must sum to 1"):
        split_by_episode(ids, (0.5, 0.2), 0)
    with pytest.raises(ValueError, match="every set needs at least one episode"):
        split_by_episode(ids[:3], (0.9, 0.05, 0.05), 0)


def _number(text, before):
    return float(re.search(re.escape(before) + r"\s*([-+0-9.]+)", text).group(1))


def test_stats_demo_reports_coverage_and_an_outlier(capsys):
    assert demo_main(["--n-train", "3000", "--n-cal", "1000", "--n-test", "4000",
                      "--width", "8"]) == 0
    out = capsys.readouterr().out
    # The printed figures against the synthetic data's known answers (reliability.synthetic),
    # tolerances about 4 standard errors at these sample sizes.
    assert _number(out, "(n_cal =") == 1000
    # Split conformal: coverage ~ 901/1001 (SE ~0.011 with 1000 calibration, 4000 test rows).
    assert abs(_number(out, "fresh rows:") - 0.9) < 0.03
    # E[d's 0.9-quantile] = (0.02 + 0.05·E[exp(0.6·x0)])·Φ⁻¹(0.95), E[exp(0.6·x0)] = exp(0.18).
    truth = (0.02 + 0.05 * np.exp(0.18)) * norm.ppf(0.95)
    assert abs(_number(out, "true quantile mean") - truth) < 0.005
    # Gaussian 8-D states: the Mahalanobis distance is chi with 8 dof, so the 0.99-quantile
    # threshold is sqrt(chi2.ppf(0.99, 8)) = 4.48 (SE ~0.07 from 2000 calibration distances) ...
    threshold = _number(out, "calibration distances) =")
    assert abs(threshold - np.sqrt(chi2.ppf(0.99, 8))) < 0.25
    # ... which flags about 1 % of fresh nominal states, and the 6 SD outlier is at distance 6.
    assert abs(_number(out, "flagged:") - 1.0) < 1.0  # printed in %
    dist = _number(out, "tightest direction: distance")
    assert abs(dist - 6.0) < 0.3 and dist > threshold and "-> FLAGGED" in out
