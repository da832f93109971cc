"""``reconvla-ur5 evaluate-policy``: checkpoints on the twin through the control loop, held-out
seeds only, the best kept by success."""

import json
import shutil
from pathlib import Path

import pytest

from reconvla_ur5 import cli
from reconvla_ur5.campaign.policy_eval import end_class, keep_best, summarise
from reconvla_ur5.reliability.metrics import wilson_interval

REPO = Path(__file__).resolve().parents[2]
TASK = "wipes_near_red_cup"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Two copies of the shipped policy; the second says its demonstrations used seed 1003."""
    root = tmp_path_factory.mktemp("ckpts")
    a, b = root / "step-a", root / "step-b"
    for d in (a, b):
        shutil.copytree(REPO / "checkpoints" / "sim", d)
    cfg = json.loads((b / "config.json").read_text())
    cfg.setdefault("training", {})["demo_seeds"] = {TASK: [1003, 1004]}
    (b / "config.json").write_text(json.dumps(cfg))
    return a, b


def test_two_checkpoints_in_two_workers_write_their_results_and_keep_the_best(checkpoints, tmp_path, capsys):
    a, b = checkpoints
    out, best = tmp_path / "eval", tmp_path / "best"
    argv = ["evaluate-policy", "--checkpoint", str(a), str(b), "--task", TASK, "--episodes", "2", "--seed", "1001",
            "--max-steps", "4", "--workers", "2", "--out", str(out), "--keep-best", str(best), "--quiet"]
    assert cli.main(argv) == 0
    for name in ("step-a", "step-b"):
        r = json.loads((out / name / "closed_loop.json").read_text())
        assert r["seeds"] == [1001, 1002] and r["max_steps"] == 4 and r["smd_gate"] is False
        assert [(e["task"], e["seed"]) for e in r["episodes"]] == [(TASK, 1001), (TASK, 1002)]
        for e in r["episodes"]:
            assert e["steps"] == 4 and not e["success"] and e["end_reason"].startswith("max_steps")
            steps = (out / name / "episodes" / f"{TASK}-s{e['seed']}" / "steps.jsonl").read_text().splitlines()
            assert len(steps) == 4
        assert r["tasks"][TASK]["successes"] == 0 and r["all"]["ends"] == {"max steps": 2}
    # The same policy on the same seeds: identical trajectories in both workers.
    steps_a = (out / "step-a" / "episodes" / f"{TASK}-s1001" / "steps.jsonl").read_text().splitlines()
    steps_b = (out / "step-b" / "episodes" / f"{TASK}-s1001" / "steps.jsonl").read_text().splitlines()
    assert [json.loads(x)["command"]["target_pose"] for x in steps_a] == \
        [json.loads(x)["command"]["target_pose"] for x in steps_b]
    # A tie keeps the later checkpoint; its closed-loop figures join its eval.json.
    assert "kept step-b" in capsys.readouterr().out
    ev = json.loads((best / "eval.json").read_text())
    assert ev["closed_loop"]["checkpoint"] == "step-b" and "executed_action" in ev
    assert (best / "model.safetensors").read_bytes() == (b / "model.safetensors").read_bytes()


def test_seeds_of_the_demonstrations_are_refused(checkpoints, tmp_path, capsys):
    _, b = checkpoints
    argv = ["evaluate-policy", "--checkpoint", str(b), "--task", TASK, "--episodes", "3", "--seed", "1002",
            "--out", str(tmp_path / "eval")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate-policy: --seed: seeds [1003, 1004]") and "held-out" in err
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize("argv, message", [
    (["--task", "nope"], "--task: 'nope' is not one of all"),
    (["--episodes", "0"], "--episodes: expected a positive integer"),
    (["--max-steps", "0"], "--max-steps: expected a positive integer"),
    (["--seed", "-1"], "--seed: expected a non-negative integer"),
])
def test_bad_arguments_get_one_line(checkpoints, tmp_path, capsys, argv, message):
    a, _ = checkpoints
    assert cli.main(["evaluate-policy", "--checkpoint", str(a), "--out", str(tmp_path / "e"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_end_classes_and_the_summary():
    rows = [
        {"task": "t", "success": True, "end_reason": "success", "protective_stop": False, "holds": 0},
        {"task": "t", "success": False, "protective_stop": True, "holds": 0,
         "end_reason": "robot_fault: servoL() returned False (...) [twin: contact force 150 N above 120 N]"},
        {"task": "t", "success": False, "protective_stop": True, "holds": 0,
         "end_reason": "robot_fault: ... [twin: joint position limit]"},
        {"task": "u", "success": False, "protective_stop": False, "holds": 3, "end_reason": "max_steps (far)"},
        {"task": "u", "success": False, "protective_stop": False, "holds": 0, "end_reason": "max_steps (far)"},
        {"task": "u", "success": False, "protective_stop": True, "holds": 0,
         "end_reason": "protective_stop [twin: contact force 121 N above 120 N] (collision: gripper touched table)"},
    ]
    assert [end_class(r) for r in rows] == ["success", "protective stop: contact force", "protective stop: joint limit",
                                            "max steps, held by safety", "max steps",
                                            "protective stop: contact force"]
    s = summarise(rows, ["t", "u"])
    assert s["tasks"]["t"]["successes"] == 1 and s["tasks"]["t"]["episodes"] == 3
    assert s["all"]["rate"] == pytest.approx(1 / 6)
    assert s["all"]["wilson95"] == pytest.approx(list(wilson_interval(1, 6)))
    assert s["tasks"]["u"]["ends"] == {"max steps": 1, "max steps, held by safety": 1,
                                       "protective stop: contact force": 1}


def test_keep_best_prefers_more_successes(checkpoints, tmp_path):
    a, b = checkpoints
    results = {"step-a": {"all": {"successes": 5}}, "step-b": {"all": {"successes": 4}}}
    assert keep_best([a, b], results, tmp_path / "best") == a.resolve()
    assert json.loads((tmp_path / "best" / "eval.json").read_text())["closed_loop"] == results["step-a"]


def test_an_evaluation_already_made_is_reused_and_other_settings_run_again(checkpoints, tmp_path):
    a, _ = checkpoints
    out = tmp_path / "eval"
    argv = ["evaluate-policy", "--checkpoint", str(a), "--task", TASK, "--episodes", "1", "--seed", "1001",
            "--max-steps", "2", "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    first = json.loads((out / "step-a" / "closed_loop.json").read_text())
    assert cli.main(argv) == 0
    assert json.loads((out / "step-a" / "closed_loop.json").read_text())["wall_s"] == first["wall_s"]   # reused
    assert cli.main([*argv[:-4], "3", "--out", str(out), "--quiet"]) == 0                              # other settings
    assert json.loads((out / "step-a" / "closed_loop.json").read_text())["max_steps"] == 3
