"""``reconvla-ur5 run`` and ``demo``: outputs, summary fields, and clear refusals."""

import json

import pytest

from reconvla_ur5 import cli
from support.cells import make_cell

EPISODE_FIELDS = {"task", "condition", "mode", "seed", "success", "halted_by_smd", "protective_stop", "steps",
                  "end_reason", "scores", "smd_gate", "safety_mode"}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """A checkpoint and calibration artifacts of a small random policy, and a config naming them."""
    return make_cell(tmp_path_factory.mktemp("cell"))


def test_run_writes_summary_and_episodes(cell, tmp_path, capsys):
    out = tmp_path / "out"
    rc = cli.main(["run", "--config", str(cell / "sim.toml"), "--task", "wipes_near_red_cup", "--mode", "cqr",
                   "--k", "3", "--episodes", "2", "--seed", "5", "--max-steps", "3", "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [e["seed"] for e in summary["episodes"]] == [5, 6]
    for ep in summary["episodes"]:
        assert EPISODE_FIELDS <= set(ep) and ep["success"] is False and ep["steps"] == 3
        assert set(ep["scores"]) == {"cqr_chosen", "cqr_min", "smd"}
        assert set(ep["scores"]["smd"]) == {"max", "mean", "final"} and ep["scores"]["smd"]["max"] is not None
        folder = out / "episodes" / f"wipes_near_red_cup-standard-cqr-s{ep['seed']}"
        assert len((folder / "steps.jsonl").read_text().splitlines()) == 3
        assert json.loads((folder / "episode.json").read_text())["seed"] == ep["seed"]
    assert not list(out.rglob("*.tmp"))
    assert "CQR bound of the executed candidate" in text and "SMD:" in text


def test_demo_quick_look(cell, tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--config", str(cell / "sim.toml"), "--max-steps", "2", "--out", str(out),
                     "--quiet"]) == 0
    ep = json.loads((out / "summary.json").read_text())["episodes"][0]
    assert ep["mode"] == "cqr" and ep["task"] == "wipes_near_red_cup" and ep["steps"] == 2
    assert "summary:" in capsys.readouterr().out


def test_missing_artifact_is_named_and_nothing_is_written(cell, tmp_path, capsys):
    cfg = tmp_path / "broken.toml"
    cfg.write_text((cell / "sim.toml").read_text().replace(str(cell / "cqr"), str(tmp_path / "nowhere")))
    out = tmp_path / "out"
    assert cli.main(["demo", "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "nowhere" / "cqr.json") in err and "calibrate" in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize("argv, match", [
    (["run", "--config", "/nonexistent.toml"], "configuration file not found"),
    (["run", "--robot", "ur5"], "host"),
])
def test_bad_command_lines_are_one_line_errors(argv, match, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1
