"""The panel's bind rules, the CLI's refusal before binding, the feed's hand-over and arithmetic."""

import numpy as np
import pytest

from reconvla_ur5.control.operator import DecisionView, OperatorChannel
from reconvla_ur5.control.records import StepRecord
from reconvla_ur5.panel.feed import PanelFeed, candidate_paths, series
from reconvla_ur5.panel.page import bound_colours
from reconvla_ur5.access import is_loopback, require_token_for, token_matches


def test_loopback_addresses():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.0.0.2", "::1", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "192.168.1.10", "::", "example.org"))


def test_a_non_loopback_bind_needs_a_token_and_forces_it():
    assert require_token_for("127.0.0.1", None) is False
    assert require_token_for("127.0.0.2", "a-long-token", require_token=True) is True
    assert require_token_for("0.0.0.0", "a-long-token") is True
    with pytest.raises(ValueError, match="needs an operator token"):
        require_token_for("0.0.0.0", None)
    with pytest.raises(ValueError, match="always requires"):
        require_token_for("10.0.0.5", "a-long-token", require_token=False)
    with pytest.raises(ValueError, match="at least 8"):
        require_token_for("127.0.0.1", "short", require_token=True)
    assert token_matches("a-long-token", "a-long-token")
    assert not token_matches("a-long-tokeN", "a-long-token") and not token_matches("", "a-long-token")
    assert not token_matches("anything", None)


def test_run_panel_off_loopback_without_token_is_refused_before_anything_binds(monkeypatch, capsys):
    from reconvla_ur5.jobs import run
    from reconvla_ur5.panel.server import Panel

    def no_page(*a, **k):
        raise AssertionError("the page process was started")

    monkeypatch.setattr(Panel, "start", no_page)
    code = run.main(["--panel", "--panel-host", "192.0.2.1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "needs an operator token" in err and len(err.strip().splitlines()) == 1


def test_candidate_paths_chain_the_position_deltas_from_the_decision_tcp():
    actions = np.zeros((2, 3, 7))
    actions[0, :, 0] = 0.01          # candidate 0: +1 cm in x per step
    actions[1, :, 1] = [0.02, -0.01, 0.0]
    view = DecisionView(0, np.array([0.4, 0.1, 0.3, 3.1, 0, 0]), actions, None, 0, {})
    p = candidate_paths(view)
    assert p.shape == (2, 4, 3)
    np.testing.assert_allclose(p[0, :, 0], [0.40, 0.41, 0.42, 0.43])
    np.testing.assert_allclose(p[1, :, 1], [0.10, 0.12, 0.11, 0.11])
    np.testing.assert_allclose(p[:, :, 2], 0.3)


def test_bound_colours_run_green_to_red_and_grey_for_missing():
    c = bound_colours(np.array([0.2, 0.1, np.nan, 0.3]), 4)
    assert c[1, 1] > c[1, 0]            # lowest bound: green
    assert c[3, 0] > c[3, 1]            # highest bound: red
    np.testing.assert_array_equal(c[2], [150, 150, 150])
    np.testing.assert_array_equal(bound_colours(None, 2), [[150, 150, 150]] * 2)


def test_feed_hands_over_each_record_once_and_series_from_records():
    ch = OperatorChannel()
    feed = PanelFeed(ch, history=3)
    for i in range(4):
        r = StepRecord(step=i, robot_time_s=0.1 * i, mode="cqr", smd=1.0 + i, smd_threshold=4.0,
                       cqr_bounds=[0.3, 0.1 * (i + 1), float("nan")], chosen_index=1, timings_ms={"step": 20.0})
        ch.publish(r)
        if i == 1:
            first, seen = feed.since(0)
            assert [r.step for r in first] == [0, 1] and seen == 2
    rest, seen = feed.since(seen)
    assert [r.step for r in rest] == [2, 3] and seen == 4 and feed.since(seen) == ([], 4)
    recs, _ = feed.since(0)
    s = series(recs)
    np.testing.assert_allclose(s.t_s, [0.1, 0.2, 0.3])        # history keeps the last 3
    np.testing.assert_allclose(s.smd, [2, 3, 4])
    np.testing.assert_allclose(s.period_ms[1:], [100, 100])
    np.testing.assert_allclose(s.cqr_chosen, [0.2, 0.3, 0.4])
    np.testing.assert_allclose(s.cqr_min, [0.2, 0.3, 0.3])
    np.testing.assert_allclose(s.cqr_max, [0.3, 0.3, 0.4])
    assert feed.version == 4


def test_run_panel_serves_runs_and_exits(cell, tmp_path, capsys):
    """``reconvla-ur5 run --panel`` end to end on loopback: autostart, 5 steps, exit."""
    import re
    import socket

    from reconvla_ur5.jobs import run
    from reconvla_ur5.control.config import DEFAULT_CONFIG

    text = DEFAULT_CONFIG.read_text()
    for key, path in (("checkpoint", cell.policy.checkpoint), ("cqr", cell.reliability.cqr),
                      ("smd", cell.reliability.smd)):
        text = re.sub(rf'^{key} = ".*"', f'{key} = "{path}"', text, count=1, flags=re.M)
    config = tmp_path / "cell.toml"
    config.write_text(text)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = run.main(["--config", str(config), "--k", "3", "--max-steps", "5", "--no-smd-gate", "--quiet",
                     "--out", str(tmp_path / "out"), "--panel", "--panel-port", str(port), "--panel-autostart",
                     "--panel-exit"])
    out = capsys.readouterr().out
    assert code == 0 and f"operator panel: http://127.0.0.1:{port}" in out
    import json

    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["k"] == 3 and summary["episodes"][0]["steps"] == 5
