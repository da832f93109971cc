"""EU-VLA action instability, episode splits, and the stats-demo command."""

import numpy as np
import pytest

from reconvla_ur5.reliability import baselines, split_by_episode
from reconvla_ur5.jobs.stats_demo import main as demo_main


def test_action_instability_by_hand():
    t = np.arange(10.0)
    a = np.zeros((10, 7))
    a[:, 0] = t ** 3  # Δ³ = 6 everywhere
    v = baselines.action_instability(a, window=8)
    w = t[-8:] ** 3
    assert v.a_pi == pytest.approx(np.abs(np.diff(w)).mean() / 7)
    assert v.a_vi == pytest.approx(np.abs(np.diff(w, 2)).mean() / 7 / 2)
    assert v.a_ai == pytest.approx(6 / 7 / 4)
    assert v.as_dict() == {"A-PI": v.a_pi, "A-VI": v.a_vi, "A-AI": v.a_ai}
    assert baselines.action_instability(a, dims=[0]).a_ai == pytest.approx(1.5)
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


def test_stats_demo_reports_coverage_and_an_outlier(capsys):
    assert demo_main(["--n-train", "3000", "--n-cal", "1000", "--n-test", "4000",
                      "--width", "8"]) == 0
    out = capsys.readouterr().out
    cov = float(out.split("fresh rows: ")[1].split()[0])
    assert abs(cov - 0.9) < 0.03
    assert "-> FLAGGED" in out
