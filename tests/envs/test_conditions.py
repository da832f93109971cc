"""Shift conditions: names, seeded draws, clutter placement, and what they change on the twin."""

import math

import numpy as np
import pytest

from reconvla_ur5.conventions import action_from_target
from reconvla_ur5.envs import conditions as C
from reconvla_ur5.envs import tasks as T
from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.task_env import TaskEnv
from reconvla_ur5.envs.expert import ScriptedExpert
from reconvla_ur5.envs.objects import catalogue_entry
from reconvla_ur5.twin.scene import SceneOptions


def test_the_four_conditions_and_a_clear_error_for_others():
    assert C.condition_names() == ["standard", "lighting", "camera", "clutter"]
    with pytest.raises(ValueError, match="unknown condition 'fog'; valid: standard, lighting, camera, clutter"):
        C.load_condition("fog")


def test_draws_are_seeded_and_within_their_ranges():
    task = T.load_task("wipes_near_red_cup")
    layout = T.sample_layout(task, 3)
    for name in C.condition_names():
        assert C.draw_condition(name, 3, task, layout) == C.draw_condition(name, 3, task, layout)
    light = [C.draw_condition("lighting", s, task, layout) for s in range(20)]
    assert len({d.light_diffuse_scale for d in light}) == 20
    assert all(1.5 <= d.light_diffuse_scale <= 1.9 for d in light)
    assert all(0 <= d.light_tilt_rad <= math.radians(12) for d in light)
    cam = [C.draw_condition("camera", s, task, layout) for s in range(20)]
    assert all(0.02 <= np.linalg.norm(d.camera_offset_pos_m) <= 0.04 for d in cam)
    std = C.draw_condition("standard", 3, task, layout)
    assert C.scene_options(std) == SceneOptions()


def test_scene_options_carry_the_draw():
    task = T.load_task("yellow_box_between_cubes")
    layout = T.sample_layout(task, 0)
    d = C.draw_condition("lighting", 0, task, layout)
    o = C.scene_options(d)
    assert o.light_diffuse_scale == pytest.approx(d.light_diffuse_scale)
    nominal = np.asarray(SceneOptions().light_dir)
    angle = math.acos(np.dot(o.light_dir, nominal) / np.linalg.norm(o.light_dir) / np.linalg.norm(nominal))
    assert angle == pytest.approx(d.light_tilt_rad, abs=1e-7) and d.light_tilt_rad > 0
    c = C.scene_options(C.draw_condition("camera", 0, task, layout))
    assert np.linalg.norm(c.scene_camera_offset_pos) > 0.019 and np.linalg.norm(c.scene_camera_offset_euler_deg) > 1


@pytest.mark.parametrize("name", T.demonstrated_task_names())
def test_clutter_stands_clear_of_objects_and_of_the_path(name):
    task = T.load_task(name)
    params = C.load_condition("clutter").params
    counts = set()
    for seed in range(15):
        layout = T.sample_layout(task, seed)
        d = C.draw_condition("clutter", seed, task, layout)
        counts.add(len(d.distractors))
        assert 2 <= len(d.distractors) <= 5
        start, goal = layout[task.moved][:2], T.goal_xy(task, layout)
        everything = {**layout, **d.distractors}
        for n, (x, y, _) in d.distractors.items():
            r = catalogue_entry(n).footprint_radius_m
            assert catalogue_entry(n).distractor
            assert params["x_m"][0] <= x <= params["x_m"][1] and params["y_m"][0] <= y <= params["y_m"][1]
            for m, (mx, my, _) in everything.items():
                if m != n:
                    assert math.dist((x, y), (mx, my)) >= r + catalogue_entry(m).footprint_radius_m + params["min_clearance_m"] - 1e-12
            clear = r + catalogue_entry(task.moved).footprint_radius_m + params["path_clearance_m"]
            assert T.segment_distance_m((x, y), start, goal) >= clear - 1e-12
    assert len(counts) > 1


def _run(env, condition, steps, render_first=True):
    obs = env.reset("wipes_near_red_cup", condition, seed=4, render=render_first)
    first = obs.images.get("scene")
    expert = ScriptedExpert(env.task)
    expert.reset(env.privileged_state(obs.robot))
    for _ in range(steps):
        target, grip = expert.act(env.privileged_state(obs.robot))
        obs = env.step(action_from_target(obs.robot.tcp_pose_base, target, grip), obs.robot, render=False)
    return first, env.twin.data.qpos.copy(), env.twin.data.qvel.copy()


def test_lighting_and_camera_change_the_image_not_the_physics():
    env = TaskEnv(load_config())
    try:
        img0, qpos0, qvel0 = _run(env, "standard", 30)
        for condition in ("lighting", "camera"):
            img, qpos, qvel = _run(env, condition, 30)
            diff = np.abs(img.astype(float) - img0.astype(float)).mean()
            assert diff > 3.0, (condition, diff)                    # intensity levels of 255
            np.testing.assert_array_equal(qpos, qpos0)              # bit for bit
            np.testing.assert_array_equal(qvel, qvel0)
        # The wrist camera sees the lighting change too, but not the scene camera's move.
        env.reset("wipes_near_red_cup", "standard", seed=4)
        wrist0 = env.twin.render("wrist").astype(float)
        env.reset("wipes_near_red_cup", "camera", seed=4)
        np.testing.assert_array_equal(env.twin.render("wrist"), wrist0)
        env.reset("wipes_near_red_cup", "lighting", seed=4)
        assert np.abs(env.twin.render("wrist") - wrist0).mean() > 1.0
    finally:
        env.close()
