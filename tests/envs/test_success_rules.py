"""The full success predicate (``tasks.evaluate`` with ``TrialEvidence``), one rule at a time, on
constructed poses and evidence: each failure has its own reason, and the first one is reported."""

import math

import numpy as np
import pytest

from reconvla_ur5.envs import tasks as T
from reconvla_ur5.envs.objects import catalogue_entry

UP = np.array([1.0, 0.0, 0.0, 0.0])
TASK = T.load_task("wipes_near_red_cup")


def tipped(deg):
    half = math.radians(deg) / 2
    return np.array([math.cos(half), math.sin(half), 0.0, 0.0])


def standing(xy, name):
    return np.array([xy[0], xy[1], catalogue_entry(name).half_height_m]), UP.copy()


@pytest.fixture
def scene():
    """(initial, final) poses where the wipes bottle stands 10 cm from the cup, plus a distractor."""
    layout = T.sample_layout(TASK, 0)
    cup = np.array(layout["red_cup"][:2])
    initial = {n: standing(xy[:2], n) for n, xy in layout.items()}
    initial["cube_1"] = standing((0.70, 0.30), "cube_1")
    final = dict(initial, wipes_bottle=standing(cup + [0.10, 0.0], "wipes_bottle"))
    return initial, final


def clean(**changes):
    """The evidence of a clean trial: released, at rest, only the moved object touched."""
    ev = {"protective_stop": "", "robot_contacts": {"wipes_bottle": (2.0, 104.3, "gripper")}, "touching_now": {},
          "speeds": {"wipes_bottle": (1e-4, 2e-3), "red_cup": (0.0, 0.0), "cube_1": (0.0, 0.0)},
          "grip_opening_m": 0.085}
    ev.update(changes)
    return T.TrialEvidence(**ev)


def test_a_clean_trial_succeeds_and_reports_its_figures(scene):
    initial, final = scene
    out = T.evaluate(TASK, initial, final, clean())
    assert out.success and out.reason == "" and out.failures == ()
    m = out.metrics
    assert m["protective_stop"] == 0.0 and m["collision_peak_force_n"] == 0.0 and m["displaced_max_m"] == 0.0
    assert m["moved_contact_force_n"] == 0.0 and m["grip_opening_m"] == 0.085
    assert m["moved_speed_mps"] == 1e-4 and m["contact_peak_force_n.wipes_bottle"] == 104.3
    assert m["distance_m"] == pytest.approx(0.10)
    # Without evidence the poses alone are judged, as before.
    assert T.evaluate(TASK, initial, final).success


def test_protective_stop_fails_first(scene):
    initial, final = scene
    out = T.evaluate(TASK, initial, final, clean(protective_stop="contact force 131 N above 120 N"))
    assert not out.success and out.reason == "protective stop: contact force 131 N above 120 N"
    assert out.metrics["protective_stop"] == 1.0


def test_collision_with_the_table_or_another_object_from_the_threshold(scene):
    initial, final = scene
    s = TASK.success
    table = clean(robot_contacts={"wipes_bottle": (2.0, 104.3, "gripper"), "table": (3.25, 9.7, "gripper")})
    out = T.evaluate(TASK, initial, final, table)
    assert not out.success and out.reason.startswith("collision: gripper touched table with 9.7 N at t=3.25 s")
    assert out.metrics["collision_peak_force_n"] == 9.7
    # A graze below the threshold is no collision; the moved object's own grasp never is.
    graze = clean(robot_contacts={"wipes_bottle": (2.0, 150.0, "gripper"), "cube_1": (7.8, 0.9 * s.collision_min_force_n,
                                                                                     "gripper")})
    assert T.evaluate(TASK, initial, final, graze).success
    both = clean(robot_contacts={"red_cup": (4.0, 5.0, "wrist_3_link"), "table": (5.0, 40.0, "forearm_link")})
    out = T.evaluate(TASK, initial, final, both)
    assert out.reason.startswith("collision: forearm_link touched table with 40.0 N") and "(+1 more)" in out.reason
    # Two-field contacts (no robot part) are accepted too.
    assert "robot touched table" in T.evaluate(TASK, initial, final, clean(robot_contacts={"table": (1.0, 20.0)})).reason


def test_other_objects_pushed_beyond_the_limit(scene):
    initial, final = scene
    s = TASK.success
    cup_pos, cup_q = final["red_cup"]
    nudged = dict(final, red_cup=(cup_pos + [0.5 * s.disturbed_max_m, 0, 0], cup_q))
    assert T.evaluate(TASK, initial, nudged, clean()).success
    pushed = dict(final, cube_1=(final["cube_1"][0] + [0.0, 0.03, 0.0], UP))
    out = T.evaluate(TASK, initial, pushed, clean())
    assert not out.success and out.reason == f"displaced: cube_1 pushed 0.030 m (> {s.disturbed_max_m:g} m)"
    assert out.metrics["displaced_max_m"] == pytest.approx(0.03)
    # The pose-only verdict has this rule too.
    assert not T.evaluate(TASK, initial, pushed).success


def test_tipping_and_upright_come_before_release(scene):
    initial, final = scene
    held = clean(touching_now={"wipes_bottle": 104.0})
    tip = dict(final, red_cup=(final["red_cup"][0], tipped(90)))
    assert T.evaluate(TASK, initial, tip, held).reason == "red_cup knocked over (tilt 90 deg)"
    tilt = dict(final, wipes_bottle=(final["wipes_bottle"][0], tipped(20)))
    out = T.evaluate(TASK, initial, tilt, held)
    assert out.reason == "wipes_bottle not upright (tilt 20 deg)" and out.failures[1].startswith("not released")


def test_not_released_while_the_robot_presses_on_the_moved_object(scene):
    initial, final = scene
    s = TASK.success
    out = T.evaluate(TASK, initial, final, clean(touching_now={"wipes_bottle": 104.3}))
    assert not out.success
    assert out.reason == f"not released: the robot presses on wipes_bottle with 104.3 N (> {s.released_max_force_n:g} N)"
    assert out.metrics["moved_contact_force_n"] == 104.3
    # Resting against an open finger without pressing, or touching something else, is released.
    assert T.evaluate(TASK, initial, final, clean(touching_now={"wipes_bottle": 0.2})).success
    assert T.evaluate(TASK, initial, final, clean(touching_now={"red_cup": 0.0})).success


def test_not_at_rest_while_the_moved_object_moves(scene):
    initial, final = scene
    s = TASK.success
    sliding = clean(speeds={"wipes_bottle": (2 * s.rest_max_speed_mps, 0.0)})
    out = T.evaluate(TASK, initial, final, sliding)
    assert not out.success and out.reason.startswith("not at rest: wipes_bottle moves at 0.010 m/s")
    spinning = clean(speeds={"wipes_bottle": (0.0, 2 * s.rest_max_angular_speed_radps)})
    assert T.evaluate(TASK, initial, final, spinning).reason.startswith("not at rest: wipes_bottle")
    # Other objects' speeds are not judged here (a pushed one is caught by its displacement).
    assert T.evaluate(TASK, initial, final, clean(speeds={"wipes_bottle": (0, 0), "red_cup": (0.1, 1.0)})).success


def test_held_above_the_goal_fails_every_rule_it_breaks_in_order(scene):
    initial, final = scene
    pos, quat = final["wipes_bottle"]
    up = dict(final, wipes_bottle=(pos + [0, 0, 0.05], quat))
    ev = clean(touching_now={"wipes_bottle": 104.3}, speeds={"wipes_bottle": (0.1, 0.0)})
    out = T.evaluate(TASK, initial, up, ev)
    assert [f.split(":")[0].split(" (")[0] for f in out.failures] == [
        "not released", "not at rest", "wipes_bottle not at rest on the table"]
    assert out.reason == out.failures[0]


def test_the_relation_is_the_last_rule(scene):
    initial, final = scene
    cup = final["red_cup"][0]
    far = dict(final, wipes_bottle=standing(cup[:2] + [0.14, 0.0], "wipes_bottle"))
    out = T.evaluate(TASK, initial, far, clean())
    assert out.failures == (f"wipes_bottle 0.140 m from red_cup (> {TASK.success.near_max_distance_m} m)",)


def test_thresholds_have_defaults_with_units_and_task_files_may_set_them():
    s = T.SuccessParams()
    assert (s.collision_min_force_n, s.disturbed_max_m, s.released_max_force_n, s.rest_max_speed_mps,
            s.rest_max_angular_speed_radps) == (3.0, 0.01, 0.5, 0.005, 0.05)
    for name in T.task_names():
        assert T.load_task(name).success.collision_min_force_n == 3.0
