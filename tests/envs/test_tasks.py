"""Task data: loading, seeded layouts, and each success predicate on constructed poses."""

import math

import numpy as np
import pytest

from reconvla_ur5.robot.kinematics import Kinematics
from reconvla_ur5.envs import tasks as T
from reconvla_ur5.twin.constants import HOME_Q_RAD
from reconvla_ur5.envs.objects import catalogue_entry

PAPER_INSTRUCTIONS = {
    "wipes_near_red_cup": "Move the wipes bottle near the red cup",
    "red_container_near_blue_bin": "Move the red container near the blue bin",
    "tissue_box_farther_from_orange_cup": "Move the tissue box farther from the orange cup",
    "yellow_box_between_cubes": "Move the yellow box to the empty space between the two cubes",
}
UP = np.array([1.0, 0.0, 0.0, 0.0])


def tipped(deg):
    half = math.radians(deg) / 2
    return np.array([math.cos(half), math.sin(half), 0.0, 0.0])


def poses(task, layout, **moved):
    """Poses of a layout standing on the table; ``moved`` overrides an object's (x, y)."""
    out = {}
    for name, (x, y, _) in layout.items():
        x, y = moved.get(name, (x, y))
        out[name] = (np.array([x, y, catalogue_entry(name).half_height_m]), UP.copy())
    return out


def test_the_paper_tasks_word_for_word_and_the_edge_variant():
    assert set(T.demonstrated_task_names()) == set(PAPER_INSTRUCTIONS)
    for name, text in PAPER_INSTRUCTIONS.items():
        assert T.load_task(name).instruction == text
    edge = T.load_task("wipes_near_red_cup_edge")
    assert edge.instruction == PAPER_INSTRUCTIONS["wipes_near_red_cup"] and not edge.demonstrate
    # Every point "near" its cup is out of a top-down reach at the bottle's grasp height.
    kin = Kinematics(tool_offset=[0, 0, 0.145, 0, 0, 0], base_frame="base")
    for seed in range(5):
        cup = np.array(T.sample_layout(edge, seed)["red_cup"][:2])
        closest = cup * (1 - edge.success.near_max_distance_m / np.linalg.norm(cup))
        ik = kin.ik([*closest, 0.12, np.pi, 0, 0], np.array(HOME_Q_RAD), max_iterations=500)
        assert not ik.success and ik.position_error_m > 1e-3
    reachable = kin.ik([0.80, 0.0, 0.12, np.pi, 0, 0], np.array(HOME_Q_RAD), max_iterations=500)
    assert reachable.success  # the same check does find reachable points


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="unknown task 'nope'; valid: .*wipes_near_red_cup"):
        T.load_task("nope")


@pytest.mark.parametrize("name", T.task_names())
def test_layout_is_seeded_and_respects_ranges_and_constraints(name):
    task = T.load_task(name)
    a, b, c = T.sample_layout(task, 7), T.sample_layout(task, 7), T.sample_layout(task, 8)
    assert a == b and a != c
    for seed in range(20):
        layout = T.sample_layout(task, seed)
        for obj, r in task.ranges.items():
            x, y, _ = layout[obj]
            assert r.x_m[0] <= x <= r.x_m[1] and r.y_m[0] <= y <= r.y_m[1]
        for con in task.constraints:
            assert con.distance_m[0] <= math.dist(layout[con.a][:2], layout[con.b][:2]) <= con.distance_m[1]
        # At the start the relation does not hold yet (nothing to do would be no task).
        start = poses(task, layout)
        assert not T.evaluate(task, start, start).success


def test_near_predicate():
    task = T.load_task("wipes_near_red_cup")
    layout = T.sample_layout(task, 0)
    init = poses(task, layout)
    cup = np.array(layout["red_cup"][:2])
    ok = poses(task, layout, wipes_bottle=cup + [0.10, 0.0])
    far = poses(task, layout, wipes_bottle=cup + [0.14, 0.0])
    assert T.evaluate(task, init, ok).success
    out = T.evaluate(task, init, far)
    assert not out.success and "from red_cup" in out.reason and out.metrics["distance_m"] == pytest.approx(0.14)
    # Near but tipped over, near but still held in the air, near but the cup knocked over.
    tip = dict(ok, wipes_bottle=(ok["wipes_bottle"][0], tipped(40)))
    assert "knocked over" in T.evaluate(task, init, tip).reason
    tilt = dict(ok, wipes_bottle=(ok["wipes_bottle"][0], tipped(20)))
    assert "not upright" in T.evaluate(task, init, tilt).reason
    held = dict(ok, wipes_bottle=(ok["wipes_bottle"][0] + [0, 0, 0.05], UP))
    assert "not at rest" in T.evaluate(task, init, held).reason
    cup_down = dict(ok, red_cup=(ok["red_cup"][0], tipped(90)))
    assert "red_cup knocked over" in T.evaluate(task, init, cup_down).reason


def test_farther_predicate_measures_the_gain_from_the_start():
    task = T.load_task("tissue_box_farther_from_orange_cup")
    layout = T.sample_layout(task, 3)
    init = poses(task, layout)
    box, cup = np.array(layout["tissue_box"][:2]), np.array(layout["orange_cup"][:2])
    away = (box - cup) / np.linalg.norm(box - cup)
    assert T.evaluate(task, init, poses(task, layout, tissue_box=box + 0.11 * away)).success
    short = T.evaluate(task, init, poses(task, layout, tissue_box=box + 0.08 * away))
    assert not short.success and "gained 0.080" in short.reason
    # Moving sideways by 11 cm gains less than 10 cm of distance.
    side = np.array([-away[1], away[0]])
    assert not T.evaluate(task, init, poses(task, layout, tissue_box=box + 0.11 * side)).success


def test_between_predicate():
    task = T.load_task("yellow_box_between_cubes")
    layout = T.sample_layout(task, 5)
    init = poses(task, layout)
    c1, c2 = np.array(layout["cube_1"][:2]), np.array(layout["cube_2"][:2])
    normal = np.array([-(c2 - c1)[1], (c2 - c1)[0]]) / np.linalg.norm(c2 - c1)
    mid = (c1 + c2) / 2
    assert T.evaluate(task, init, poses(task, layout, yellow_box=mid + 0.03 * normal)).success
    assert not T.evaluate(task, init, poses(task, layout, yellow_box=mid + 0.04 * normal)).success
    assert not T.evaluate(task, init, poses(task, layout, yellow_box=c1 + 0.2 * (c2 - c1))).success
    # Beyond a cube on the same line is not between them.
    assert not T.evaluate(task, init, poses(task, layout, yellow_box=c2 + 0.5 * (c2 - c1))).success
    t, off = T.between_coordinates(mid, c1, c2)
    assert t == pytest.approx(0.5) and off == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("name", T.demonstrated_task_names())
def test_goal_satisfies_the_relation_and_lies_in_the_workspace(name):
    task = T.load_task(name)
    ws = T.load_workspace()
    for seed in range(30):
        layout = T.sample_layout(task, seed)
        goal = T.goal_xy(task, layout)
        assert ws.contains(goal)
        init = poses(task, layout)
        assert T.evaluate(task, init, poses(task, layout, **{task.moved: goal})).success, seed


def test_bad_task_file_names_the_field(tmp_path, monkeypatch):
    bad = tmp_path / "broken.toml"
    bad.write_text('name = "broken"\ninstruction = "x"\nrelation = "under"\nmoved = "red_cup"\n'
                   'references = ["blue_bin"]\nmax_steps = 10\n')
    monkeypatch.setattr(T, "TASKS_DIR", tmp_path)
    T.load_task.cache_clear()
    try:
        with pytest.raises(ValueError, match=r"broken.toml: relation: expected one of"):
            T.load_task("broken")
    finally:
        T.load_task.cache_clear()


def test_catalogue_objects_fit_the_gripper_and_bad_entries_are_named(tmp_path):
    from reconvla_ur5.envs import objects as O

    for name in T.demonstrated_task_names():
        e = catalogue_entry(T.load_task(name).moved)
        narrow = 2 * (min(e.size[:2]) if e.shape == "box" else e.size[0])
        assert narrow < 0.085 - 0.01, (e.name, narrow)         # the 2F-85's stroke, with room
    assert len(O.distractor_names()) >= 5
    bad = tmp_path / "objects.toml"
    bad.write_text('[objects.rock]\nshape = "sphere"\nsize = [0.1]\nmass_kg = 1.0\nrgba = [1, 1, 1, 1]\n')
    with pytest.raises(ValueError, match=r"objects.toml: \[objects.rock\].shape: expected one of"):
        O.load_catalogue(bad)
    with pytest.raises(ValueError, match="no object 'rock'; valid: .*wipes_bottle"):
        catalogue_entry("rock")
