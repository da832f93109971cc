"""The README's main job, ``reconvla-ur5 demo``, on the shipped sim policy and calibration:
five steps of it, and its whole default episode, which must succeed (the README says so)."""

import json

from reconvla_ur5 import cli
from reconvla_ur5.control.config import DEFAULT_CONFIG, load_config


def shipped_paths():
    cfg = load_config(DEFAULT_CONFIG)
    return [cfg.policy.checkpoint / "config.json", cfg.reliability.cqr / "cqr.json", cfg.reliability.smd / "smd.json"]


def run_demo(tmp_path, *extra):
    out = tmp_path / "demo"
    rc = cli.main(["demo", "--out", str(out), "--quiet", *extra])
    return rc, out


def test_demo_short_on_the_shipped_artifacts(tmp_path, capsys):
    missing = [str(p) for p in shipped_paths() if not p.is_file()]
    assert not missing, f"shipped artifacts missing: {missing}"
    rc, out = run_demo(tmp_path, "--max-steps", "5")
    assert rc == 0, capsys.readouterr().err
    ep = json.loads((out / "summary.json").read_text())["episodes"][0]
    assert ep["mode"] == "cqr" and ep["steps"] >= 1 and not ep["protective_stop"]
    assert ep["scores"]["cqr_chosen"]["max"] is not None and ep["scores"]["smd"]["max"] is not None


def test_demo_full_episode_succeeds(tmp_path, capsys):
    rc, out = run_demo(tmp_path)
    assert rc == 0, capsys.readouterr().err
    ep = json.loads((out / "summary.json").read_text())["episodes"][0]
    assert ep["success"] and ep["end_reason"] == "success", ep["end_reason"]
    assert not ep["protective_stop"] and ep["halts"] == 0 and ep["mode"] == "cqr" and ep["smd_gate"]
    assert "success" in capsys.readouterr().out
