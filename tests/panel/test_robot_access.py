"""The panel reaches the robot only through the announced trial: the arm's own API (status,
unlock) and the twin's scene — checked in its source and on a real twin scene."""

import ast
import time
from pathlib import Path

import pytest

import reconvla_ur5.panel
from reconvla_ur5.control.config import load_config
from reconvla_ur5.control.operator import Answer, LoopStatus, OperatorChannel, Trial
from reconvla_ur5.envs.task_env import TaskEnv
from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel import server
from reconvla_ur5.envs.objects import catalogue_entry
from reconvla_ur5.panel.server import Panel
from reconvla_ur5.panel.twin_scene import twin_scene
from reconvla_ur5.robot import interface as ur

TASK = "wipes_near_red_cup"
# What an Arm wraps (its backend and the backend's interfaces) and its command lock.
ARM_INTERNALS = {"backend", "control", "receive", "dashboard", "gripper", "lock"}


def test_the_panel_package_never_reaches_into_an_arm():
    found = []
    for path in sorted(Path(reconvla_ur5.panel.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr in ARM_INTERNALS:
                found.append(f"{path.name}:{node.lineno}: .{node.attr}")
    assert not found, "the panel must use the Arm's own API (Arm.status, Arm.unlock_protective_stop): " + \
        ", ".join(found)


@pytest.fixture
def env():
    e = TaskEnv(load_config())
    e.reset(TASK, "standard", seed=0, render=False)
    yield e
    e.close()


def test_snapshots_and_the_unlock_go_through_the_announced_arm_and_scene(env, tmp_path, monkeypatch):
    channel = OperatorChannel()
    panel = Panel(channel)  # not started: no page process, the snapshots are taken here
    assert panel._snapshot().robot == {} and panel._snapshot().trial is None
    with pytest.raises(RuntimeError, match="no robot connected yet"):
        panel._act(p.Command(0, p.UNLOCK))

    channel.begin_trial(Trial(name="t0", index=0, total=2, task=TASK, condition="standard", mode="cqr", k=4,
                              seed=0, folder=tmp_path), arm=env.arm, scene=env.twin)
    snap = panel._snapshot()
    assert snap.robot == {"robot_mode": ur.ROBOT_MODE_RUNNING, "safety_mode": ur.SAFETY_MODE_NORMAL,
                          "protective": False}
    assert snap.trial == {"index": 0, "total": 2, "name": "t0", "task": TASK, "condition": "standard", "mode": "cqr",
                          "k": 4, "seed": 0, "next_setup": "the twin lays out the next scene itself"}
    assert snap.twin == twin_scene(env.twin)
    # The operator sees the scene the arm acts in: the table and every object, each with its shape.
    parents = {g.parent for g in snap.twin}
    assert parents == {"table", *env.twin.object_names}
    table = next(g for g in snap.twin if g.parent == "table")
    assert table.kind == "box" and min(table.size) > 0
    for name in env.twin.object_names:  # each drawn as the catalogue's shape
        assert {g.kind for g in snap.twin if g.parent == name} == {catalogue_entry(name).shape}
    assert set(snap.objects) == set(env.twin.object_names) and snap.twin_id == id(env.twin)
    assert panel._snapshot().twin is None  # the scene's geometry is sent once per twin

    env.arm.control.triggerProtectiveStop()
    snap = panel._snapshot()
    assert snap.robot["protective"] and snap.robot["safety_mode"] == ur.SAFETY_MODE_PROTECTIVE_STOP
    assert snap.unlock[0] is False and "UR allows an unlock 5 s after the stop" in snap.unlock[1]
    with pytest.raises(RuntimeError, match="UR allows an unlock"):
        panel._act(p.Command(0, p.UNLOCK))
    monkeypatch.setattr(server, "UNLOCK_DELAY_S", 0.0)  # the twin in-process does not model UR's delay
    assert panel._snapshot().unlock == (True, "")
    assert panel._act(p.Command(0, p.UNLOCK))[0] == "Protective stop unlocked"
    assert not env.arm.status().protective_stopped
    assert panel._snapshot().unlock == (False, "the robot is not protective-stopped")


@pytest.mark.parametrize("after, confirmed_needed", [("pause", False), ("halt", True)])
def test_resume_needs_confirmation_after_a_halt_but_not_after_the_operators_own_pause(after, confirmed_needed):
    """The panel reads whether a resume must be confirmed from the channel, which the loop sets
    when it halts (pause: the operator's own stop, so no confirmation)."""
    import threading

    channel = OperatorChannel()
    panel = Panel(channel)
    answers = []
    waiter = threading.Thread(target=lambda: answers.append(channel.wait_for_decision(
        f"operator {after}", None, confirm_resume=after != "pause")))
    waiter.start()
    deadline = time.monotonic() + 5.0
    while channel.status != LoopStatus.HALTED and time.monotonic() < deadline:
        time.sleep(0.01)
    assert panel._snapshot().resume_needs_confirmation is confirmed_needed
    if confirmed_needed:
        with pytest.raises(RuntimeError, match="needs the confirmation"):
            panel._act(p.Command(0, p.RESUME))
        assert channel.status == LoopStatus.HALTED
    panel._act(p.Command(0, p.RESUME, {"confirmed": True} if confirmed_needed else {}))
    waiter.join(5.0)
    assert answers == [Answer.RESUME]
