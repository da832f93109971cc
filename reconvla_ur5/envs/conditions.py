"""Scene conditions (``tasks/conditions.toml``): standard, lighting, camera, clutter.

A condition is a family of scenes; :func:`draw_condition` picks one member from the
episode's seed (same seed, same scene) and :func:`scene_options` turns it into the scene
builder's ``SceneOptions``, with the distractors as extra ``ObjectSpec``s. The draw uses
its own random stream keyed by the condition's name, so a task's initial layout for a
seed is the same under every condition and conditions can be compared seed by seed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reconvla_ur5.files import read_toml
from reconvla_ur5.envs.objects import catalogue_entry, distractor_names, object_spec
from reconvla_ur5.envs.tasks import (TASKS_DIR, Layout, Task, footprints_clear, goal_xy, rng_for,
                                    segment_distance_m)
from reconvla_ur5.rotations import euler_xyz_from_quat, matrix_from_quat, quat_from_rotvec

CONDITIONS_PATH = TASKS_DIR / "conditions.toml"

# The fields each condition may carry, and the interval each range must lie in.
_FIELDS = {
    "standard": {},
    "lighting": {"light_diffuse_scale": (0.0, 10.0), "light_dir_jitter_deg": (0.0, 90.0)},
    "camera": {"position_offset_m": (0.0, 0.5), "rotation_offset_deg": (0.0, 45.0)},
    "clutter": {"count": (0.0, 20.0), "x_m": (-1.0, 1.0), "y_m": (-1.0, 1.0), "min_clearance_m": (0.0, 1.0),
                "path_clearance_m": (0.0, 1.0)},
}
_SCALARS = {"min_clearance_m", "path_clearance_m"}


@dataclass(frozen=True)
class Condition:
    """One entry of ``conditions.toml``: its name, description and parameter ranges."""

    name: str
    description: str
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ConditionDraw:
    """One seeded member of a condition, in plain numbers.

    ``light_diffuse_scale`` multiplies the nominal directional light; the light direction
    is tilted from the nominal one by ``light_tilt_rad`` towards azimuth ``light_azimuth_rad``
    (about the nominal direction);
    ``camera_offset_pos_m`` / ``camera_offset_euler_deg`` move the scene camera
    (``xyz`` Euler angles, degrees); ``distractors`` is a layout of catalogue distractors.
    """

    condition: str
    seed: int
    light_diffuse_scale: float = 1.0
    light_tilt_rad: float = 0.0
    light_azimuth_rad: float = 0.0
    camera_offset_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_offset_euler_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    distractors: Layout = field(default_factory=dict)


@functools.cache
def load_conditions(path: Path = CONDITIONS_PATH) -> dict[str, Condition]:
    """Every condition of ``conditions.toml``, validated."""
    raw = read_toml(path, "conditions file")
    conditions = {}
    for name, body in raw.items():
        if name not in _FIELDS:
            raise ValueError(f"{path}: [{name}]: unknown condition kind; valid: {', '.join(_FIELDS)}")
        params = {}
        for key, value in body.items():
            if key == "description":
                continue
            if key not in _FIELDS[name]:
                raise ValueError(f"{path}: [{name}].{key}: unknown field; valid: {', '.join(_FIELDS[name]) or 'none'}")
            lo, hi = _FIELDS[name][key]
            if key in _SCALARS:
                if not isinstance(value, (int, float)) or not lo <= value <= hi:
                    raise ValueError(f"{path}: [{name}].{key}: expected a number in [{lo}, {hi}], got {value!r}")
                params[key] = float(value)
                continue
            if (not isinstance(value, list) or len(value) != 2
                    or not all(isinstance(v, (int, float)) for v in value)
                    or not lo <= value[0] <= value[1] <= hi):
                raise ValueError(f"{path}: [{name}].{key}: expected [low, high] within [{lo}, {hi}], got {value!r}")
            params[key] = (value[0], value[1])
        missing = set(_FIELDS[name]) - set(params)
        if missing:
            raise ValueError(f"{path}: [{name}]: missing fields {sorted(missing)}")
        conditions[name] = Condition(name, str(body.get("description", "")), params)
    return conditions


def condition_names() -> list[str]:
    """The conditions in file order."""
    return list(load_conditions())


def load_condition(name: str) -> Condition:
    """The condition called ``name``; a ValueError lists the valid names otherwise."""
    conditions = load_conditions()
    if name not in conditions:
        raise ValueError(f"unknown condition {name!r}; valid: {', '.join(conditions)}")
    return conditions[name]


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def draw_distractors(params: dict, task: Task, layout: Layout, rng: np.random.Generator,
                     max_tries: int = 5_000) -> Layout:
    """Distractors that stand clear of every object and of the moved object's path to its goal."""
    count = int(rng.integers(int(params["count"][0]), int(params["count"][1]) + 1))
    names = [str(n) for n in rng.permutation(distractor_names())[:count]]
    start = np.array(layout[task.moved][:2])
    goal = goal_xy(task, layout, strict=task.demonstrate)
    r_moved = catalogue_entry(task.moved).footprint_radius_m
    placed = {o: (layout[o][:2], catalogue_entry(o).footprint_radius_m) for o in layout}
    out: Layout = {}
    for name in names:
        r = catalogue_entry(name).footprint_radius_m
        for _ in range(max_tries):
            xy = (float(rng.uniform(*params["x_m"])), float(rng.uniform(*params["y_m"])))
            if segment_distance_m(xy, start, goal) < r + r_moved + params["path_clearance_m"]:
                continue
            if all(footprints_clear(xy, r, pxy, pr, params["min_clearance_m"]) for pxy, pr in placed.values()):
                yaw = float(rng.uniform(-math.pi, math.pi))
                out[name] = (xy[0], xy[1], yaw)
                placed[name] = (xy, r)
                break
        # A distractor that finds no room is left out: a dense scene is still a cluttered one.
    return out


def draw_condition(name: str, seed: int, task: Task, layout: Layout) -> ConditionDraw:
    """The member of condition ``name`` for ``seed`` (the clutter depends on the task's layout)."""
    cond = load_condition(name)
    rng = rng_for(seed, "condition", name)
    p = cond.params
    if name == "lighting":
        return ConditionDraw(name, seed, light_diffuse_scale=float(rng.uniform(*p["light_diffuse_scale"])),
                             light_tilt_rad=math.radians(float(rng.uniform(*p["light_dir_jitter_deg"]))),
                             light_azimuth_rad=float(rng.uniform(-math.pi, math.pi)))
    if name == "camera":
        offset = _random_unit(rng) * float(rng.uniform(*p["position_offset_m"]))
        rotvec = _random_unit(rng) * math.radians(float(rng.uniform(*p["rotation_offset_deg"])))
        euler = euler_xyz_from_quat(quat_from_rotvec(rotvec)) * (180.0 / math.pi)
        return ConditionDraw(name, seed, camera_offset_pos_m=tuple(float(v) for v in offset),
                             camera_offset_euler_deg=tuple(float(v) for v in euler))
    if name == "clutter":
        return ConditionDraw(name, seed, distractors=draw_distractors(p, task, layout, rng))
    return ConditionDraw(name, seed)


def scene_options(draw: ConditionDraw, base=None):
    """The scene builder's ``SceneOptions`` for a drawn condition, starting from ``base``."""
    from reconvla_ur5.twin.scene import SceneOptions

    base = base if base is not None else SceneOptions()
    light_dir = tuple(base.light_dir)
    if draw.light_tilt_rad:
        d = np.asarray(light_dir, dtype=float) / np.linalg.norm(light_dir)
        # Tilt axis: perpendicular to the nominal direction, turned by the azimuth about it.
        u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        axis = math.cos(draw.light_azimuth_rad) * u + math.sin(draw.light_azimuth_rad) * np.cross(d, u)
        light_dir = tuple(float(v) for v in matrix_from_quat(quat_from_rotvec(axis * draw.light_tilt_rad)) @ d)
    return dataclasses.replace(
        base,
        light_diffuse_scale=float(base.light_diffuse_scale) * draw.light_diffuse_scale,
        light_dir=light_dir,
        scene_camera_offset_pos=tuple(float(a + b) for a, b in zip(base.scene_camera_offset_pos,
                                                                   draw.camera_offset_pos_m)),
        scene_camera_offset_euler_deg=tuple(float(a + b) for a, b in zip(base.scene_camera_offset_euler_deg,
                                                                         draw.camera_offset_euler_deg)),
    )


def distractor_specs(draw: ConditionDraw, table_top_z_m: float = 0.0) -> list:
    """The drawn distractors as ``ObjectSpec``s standing on the table."""
    return [object_spec(n, x, y, yaw, table_top_z_m) for n, (x, y, yaw) in draw.distractors.items()]
