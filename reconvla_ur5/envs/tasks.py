"""The move-near tasks (``tasks/*.toml``): loading, seeded initial layouts, success predicates.

A task names a *moved* object, its *references* and a *relation*:

- ``near``: the moved object ends within ``near_max_distance_m`` of the reference
  (centre to centre on the table plane);
- ``farther``: its distance to the reference grows by at least ``farther_min_gain_m``;
- ``between``: it ends on the centre line of the two references, within
  ``between_max_offset_m`` of the line and inside ``between_fraction`` of the way along it.

The paper counts a trial a success when it reaches the target relation "without collisions,
tipping, or unsafe joint excursions". :func:`evaluate` checks these rules in this order and
says the first that fails (``Outcome.reason``; ``Outcome.failures`` lists them all):

1. ``protective stop``: none during the trial (the twin's controller stops on joint limits,
   the safety boundary, contact force, singularities: the unsafe excursions);
2. ``collision``: the robot (an arm link or the gripper) touched the table, the floor or an
   object other than the moved one with a peak normal force ≥ ``collision_min_force_n``
   (the expert's fingertip grazing a cube: ≤ 1.5 N; a fingertip set down on the table or
   pushing a cube: ≥ 4 N);
3. scene intact: no object (distractors included) tipped (tilt > ``knocked_max_tilt_deg``)
   or fell off the table (``fallen_drop_m`` below its start);
4. ``displaced``: no object but the moved one pushed more than ``disturbed_max_m`` on the
   table plane;
5. the moved object upright (tilt ≤ ``upright_max_tilt_deg``);
6. ``not released``: the robot no longer presses on the moved object (normal force ≤
   ``released_max_force_n``; a gripper closed on it presses with ~100 N);
7. ``not at rest``: the moved object moves slower than ``rest_max_speed_mps`` and
   ``rest_max_angular_speed_radps``;
8. on the table: its centre within ``rest_tolerance_m`` of its start height;
9. the relation.

Rules 1, 2, 6 and 7 need what the simulator saw (:class:`TrialEvidence`: the twin's contact
log, what the robot touches now, object speeds, the protective stop); without evidence
:func:`evaluate` judges the poses alone (rules 3–5, 8, 9). Everything here is a pure function.

Poses are ``(pos (3,), quat_wxyz (4,))`` in the robot base frame, metres; layouts (what a
task samples) are ``{name: (x_m, y_m, yaw_rad)}`` of upright objects on the table.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reconvla_ur5.envs.objects import catalogue_entry
from reconvla_ur5.files import REPO_ROOT, read_toml

TASKS_DIR = REPO_ROOT / "tasks"
WORKSPACE_PATH = TASKS_DIR / "workspace.toml"
NON_TASK_FILES = ("conditions.toml", "workspace.toml")
RELATIONS = ("near", "farther", "between")

Layout = dict[str, tuple[float, float, float]]
Pose = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class PlacementRange:
    """Uniform ranges of one object's initial pose (base frame, metres; yaw in degrees)."""

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    yaw_deg: tuple[float, float]


@dataclass(frozen=True)
class DistanceConstraint:
    """The initial table-plane distance between objects ``a`` and ``b`` lies in ``distance_m``."""

    a: str
    b: str
    distance_m: tuple[float, float]


@dataclass(frozen=True)
class SuccessParams:
    """Thresholds of the success predicate (see the module docstring)."""

    near_max_distance_m: float | None = None
    farther_min_gain_m: float | None = None
    between_max_offset_m: float | None = None
    between_fraction: tuple[float, float] | None = None
    upright_max_tilt_deg: float = 15.0
    knocked_max_tilt_deg: float = 25.0
    rest_tolerance_m: float = 0.015   # the moved object's centre within this of its rest height
    fallen_drop_m: float = 0.05       # an object this far below its rest height left the table
    # Thresholds measured on the scripted expert (docs/conventions.md, "Success"):
    collision_min_force_n: float = 3.0         # robot on table / other object: a collision from here
    disturbed_max_m: float = 0.01              # other objects pushed at most this on the table plane
    released_max_force_n: float = 0.5          # robot's normal force on the moved object at the end
    rest_max_speed_mps: float = 0.005          # the moved object at rest: linear speed below this
    rest_max_angular_speed_radps: float = 0.05  # ... and angular speed below this


@dataclass(frozen=True)
class Task:
    """One task file. ``max_steps`` counts decisions at 10 Hz."""

    name: str
    instruction: str
    relation: str
    moved: str
    references: tuple[str, ...]
    max_steps: int
    demonstrate: bool
    min_clearance_m: float
    ranges: dict[str, PlacementRange]
    constraints: tuple[DistanceConstraint, ...]
    success: SuccessParams
    path: Path = field(compare=False)

    @property
    def objects(self) -> tuple[str, ...]:
        """Every object of the task: the moved one first, then the references."""
        return (self.moved, *self.references)


@dataclass(frozen=True)
class Workspace:
    """The table area where object centres may be put down (base frame, metres)."""

    place_x_m: tuple[float, float]
    place_y_m: tuple[float, float]

    def contains(self, xy) -> bool:
        return self.place_x_m[0] <= xy[0] <= self.place_x_m[1] and self.place_y_m[0] <= xy[1] <= self.place_y_m[1]


@dataclass(frozen=True)
class Outcome:
    """A success verdict, the first reason it failed (``""`` on success) and the figures behind
    it; ``failures`` lists every failed rule's reason, in the rules' order."""

    success: bool
    reason: str
    metrics: dict[str, float]
    failures: tuple[str, ...] = ()


@dataclass(frozen=True)
class TrialEvidence:
    """What the simulator saw during a trial, beyond the poses (``TaskEnv.outcome`` gathers it).

    ``protective_stop``: the cause of a protective stop during the trial (``""``: none);
    ``robot_contacts``: every non-robot body the robot touched since the start, by name
    (``table``, ``floor``, objects) → ``(first_time_s, peak_force_n[, robot part])``;
    ``touching_now``: what the robot touches at the end → normal force (N);
    ``speeds``: object → ``(linear m/s, angular rad/s)`` at the end;
    ``grip_opening_m``: the gripper's opening at the end (reported, not judged).
    """

    protective_stop: str = ""
    robot_contacts: Mapping[str, tuple] = field(default_factory=dict)
    touching_now: Mapping[str, float] = field(default_factory=dict)
    speeds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    grip_opening_m: float | None = None


# ---------------------------------------------------------------- loading

def _interval(where: str, value, lo: float = -math.inf) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected [low, high], got {value!r}") from None
    if not (lo <= a <= b) or not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"{where}: expected finite [low, high] with {lo} <= low <= high, got {value!r}")
    return a, b


def _positive(where: str, value) -> float:
    if not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{where}: expected a positive number, got {value!r}")
    return float(value)


def task_names() -> list[str]:
    """Every task under ``tasks/`` (file stems), sorted."""
    return sorted(p.stem for p in TASKS_DIR.glob("*.toml") if p.name not in NON_TASK_FILES)


def demonstrated_task_names() -> list[str]:
    """The tasks ``record-demos --task all`` records (``demonstrate = true``), sorted."""
    return [n for n in task_names() if load_task(n).demonstrate]


@functools.cache
def load_workspace(path: Path = WORKSPACE_PATH) -> Workspace:
    """``tasks/workspace.toml``."""
    raw = read_toml(path, "workspace file")
    return Workspace(_interval(f"{path}: place_x_m", raw.get("place_x_m")),
                     _interval(f"{path}: place_y_m", raw.get("place_y_m")))


@functools.cache
def load_task(name: str) -> Task:
    """The task called ``name`` (``tasks/<name>.toml``), validated; a ValueError names the bad field."""
    names = task_names()
    if name not in names:
        raise ValueError(f"unknown task {name!r}; valid: {', '.join(names)}")
    path = TASKS_DIR / f"{name}.toml"
    raw = read_toml(path, "task file")

    def need(key, kind):
        v = raw.get(key)
        if not isinstance(v, kind):
            raise ValueError(f"{path}: {key}: expected {kind.__name__}, got {v!r}")
        return v

    if need("name", str) != name:
        raise ValueError(f"{path}: name: expected {name!r} (the file's stem), got {raw['name']!r}")
    relation = need("relation", str)
    if relation not in RELATIONS:
        raise ValueError(f"{path}: relation: expected one of {RELATIONS}, got {relation!r}")
    moved = need("moved", str)
    references = tuple(need("references", list))
    want_refs = 2 if relation == "between" else 1
    if len(references) != want_refs:
        raise ValueError(f"{path}: references: a {relation!r} task names {want_refs}, got {list(references)!r}")
    for obj in (moved, *references):
        try:
            catalogue_entry(obj)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    max_steps = need("max_steps", int)
    if max_steps <= 0:
        raise ValueError(f"{path}: max_steps: expected a positive integer, got {max_steps!r}")

    placement = raw.get("placement", {})
    min_clearance = float(placement.get("min_clearance_m", 0.0))
    ranges = {}
    for obj in (moved, *references):
        r = placement.get("objects", {}).get(obj)
        if not isinstance(r, dict):
            raise ValueError(f"{path}: [placement.objects.{obj}]: missing (x_m, y_m, yaw_deg ranges)")
        w = f"{path}: placement.objects.{obj}"
        ranges[obj] = PlacementRange(_interval(f"{w}.x_m", r.get("x_m")), _interval(f"{w}.y_m", r.get("y_m")),
                                     _interval(f"{w}.yaw_deg", r.get("yaw_deg", [0.0, 0.0])))
    extra = set(placement.get("objects", {})) - set(ranges)
    if extra:
        raise ValueError(f"{path}: placement.objects: {sorted(extra)} are not objects of this task")
    constraints = []
    for i, c in enumerate(placement.get("constraints", [])):
        w = f"{path}: placement.constraints[{i}]"
        if c.get("a") not in ranges or c.get("b") not in ranges:
            raise ValueError(f"{w}: a and b must name objects of this task, got {c.get('a')!r}, {c.get('b')!r}")
        constraints.append(DistanceConstraint(c["a"], c["b"], _interval(f"{w}.distance_m", c.get("distance_m"), 0.0)))

    s = raw.get("success", {})
    w = f"{path}: success"
    kw = {}
    if relation == "near":
        kw["near_max_distance_m"] = _positive(f"{w}.near_max_distance_m", s.get("near_max_distance_m"))
    elif relation == "farther":
        kw["farther_min_gain_m"] = _positive(f"{w}.farther_min_gain_m", s.get("farther_min_gain_m"))
    else:
        kw["between_max_offset_m"] = _positive(f"{w}.between_max_offset_m", s.get("between_max_offset_m"))
        kw["between_fraction"] = _interval(f"{w}.between_fraction", s.get("between_fraction"), 0.0)
    for key in ("upright_max_tilt_deg", "knocked_max_tilt_deg", "rest_tolerance_m", "fallen_drop_m",
                "collision_min_force_n", "disturbed_max_m", "released_max_force_n", "rest_max_speed_mps",
                "rest_max_angular_speed_radps"):
        if key in s:
            kw[key] = _positive(f"{w}.{key}", s[key])
    unknown = set(s) - set(SuccessParams.__dataclass_fields__)
    if unknown:
        raise ValueError(f"{w}: unknown fields {sorted(unknown)}; valid: {sorted(SuccessParams.__dataclass_fields__)}")
    return Task(name=name, instruction=need("instruction", str), relation=relation, moved=moved,
                references=references, max_steps=max_steps, demonstrate=bool(raw.get("demonstrate", True)),
                min_clearance_m=min_clearance, ranges=ranges, constraints=tuple(constraints),
                success=SuccessParams(**kw), path=path)


# ---------------------------------------------------------------- seeded layouts

def rng_for(seed: int, *names: str) -> np.random.Generator:
    """A generator keyed by the seed and names (stable across runs and machines, unlike ``hash``)."""
    return np.random.default_rng([int(seed), *(zlib.crc32(n.encode()) for n in names)])


def footprints_clear(xy_a, r_a: float, xy_b, r_b: float, clearance_m: float) -> bool:
    """Whether two footprint circles keep ``clearance_m`` between them."""
    return math.dist(xy_a, xy_b) >= r_a + r_b + clearance_m


def sample_layout(task: Task, seed: int, max_tries: int = 10_000) -> Layout:
    """The initial layout of ``task`` for ``seed``: the same seed always gives the same layout.

    Rejection sampling from the placement ranges until every pair keeps the clearance and
    every distance constraint holds.
    """
    rng = rng_for(seed, "layout", task.name)
    radius = {o: catalogue_entry(o).footprint_radius_m for o in task.objects}
    for _ in range(max_tries):
        layout = {}
        for obj, r in task.ranges.items():
            layout[obj] = (float(rng.uniform(*r.x_m)), float(rng.uniform(*r.y_m)),
                           math.radians(float(rng.uniform(*r.yaw_deg))))
        objs = list(layout)
        ok = all(footprints_clear(layout[a][:2], radius[a], layout[b][:2], radius[b], task.min_clearance_m)
                 for i, a in enumerate(objs) for b in objs[i + 1:])
        ok = ok and all(c.distance_m[0] <= math.dist(layout[c.a][:2], layout[c.b][:2]) <= c.distance_m[1]
                        for c in task.constraints)
        if ok:
            return layout
    raise ValueError(f"{task.path}: placement: no layout satisfies the ranges and constraints "
                     f"in {max_tries} draws; widen the ranges")


# ---------------------------------------------------------------- predicates (pure)

def tilt_deg(quat_wxyz) -> float:
    """Angle between the object's z axis and the vertical, degrees."""
    w, x, y, z = np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz)
    zz = 1.0 - 2.0 * (x * x + y * y)   # R[2, 2]
    return math.degrees(math.acos(max(-1.0, min(1.0, zz))))


def segment_distance_m(p, a, b) -> float:
    """Distance on the table plane from point ``p`` to the segment ``a``–``b``, metres."""
    p, a, b = (np.asarray(v, dtype=float)[:2] for v in (p, a, b))
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def planar_distance_m(pos_a, pos_b) -> float:
    """Distance on the table plane (x, y), metres."""
    return math.hypot(pos_a[0] - pos_b[0], pos_a[1] - pos_b[1])


def near(pos_moved, pos_ref, max_distance_m: float) -> bool:
    return planar_distance_m(pos_moved, pos_ref) <= max_distance_m


def farther(pos_moved, pos_ref, initial_distance_m: float, min_gain_m: float) -> bool:
    return planar_distance_m(pos_moved, pos_ref) >= initial_distance_m + min_gain_m


def between_coordinates(pos_moved, pos_a, pos_b) -> tuple[float, float]:
    """``(fraction along a→b, offset from the a–b line in metres)`` of the moved object."""
    a, b, p = (np.asarray(v, dtype=float)[:2] for v in (pos_a, pos_b, pos_moved))
    ab = b - a
    length = float(np.linalg.norm(ab))
    if length == 0.0:
        return math.nan, math.inf
    t = float(np.dot(p - a, ab)) / length ** 2
    offset = abs(float(ab[0] * (p - a)[1] - ab[1] * (p - a)[0])) / length
    return t, offset


def between(pos_moved, pos_a, pos_b, max_offset_m: float, fraction: tuple[float, float]) -> bool:
    t, offset = between_coordinates(pos_moved, pos_a, pos_b)
    return fraction[0] <= t <= fraction[1] and offset <= max_offset_m


def relation_holds(task: Task, initial: dict[str, Pose], final: dict[str, Pose]) -> tuple[bool, str, dict]:
    """Whether the task's relation holds in ``final`` (rule 9 alone): ``(ok, reason if not, figures)``."""
    s = task.success
    pos = final[task.moved][0]
    ref = [final[r][0] for r in task.references]
    if task.relation == "near":
        d = planar_distance_m(pos, ref[0])
        why = f"{task.moved} {d:.3f} m from {task.references[0]} (> {s.near_max_distance_m} m)"
        return near(pos, ref[0], s.near_max_distance_m), why, {"distance_m": d}
    if task.relation == "farther":
        d0 = planar_distance_m(initial[task.moved][0], initial[task.references[0]][0])
        d = planar_distance_m(pos, ref[0])
        why = f"{task.moved} gained {d - d0:.3f} m from {task.references[0]} (< {s.farther_min_gain_m} m)"
        return (farther(pos, ref[0], d0, s.farther_min_gain_m), why,
                {"initial_distance_m": d0, "distance_m": d})
    t, offset = between_coordinates(pos, ref[0], ref[1])
    why = f"{task.moved} not between the references (fraction {t:.2f}, offset {offset:.3f} m)"
    return (between(pos, ref[0], ref[1], s.between_max_offset_m, s.between_fraction), why,
            {"between_fraction": t, "between_offset_m": offset})


def collisions(task: Task, robot_contacts: Mapping[str, tuple], min_force_n: float) -> list[tuple[str, tuple]]:
    """The robot's contacts that count as collisions: anything but the moved object touched
    with a peak normal force ≥ ``min_force_n``, hardest first."""
    hits = [(name, c) for name, c in robot_contacts.items() if name != task.moved and c[1] >= min_force_n]
    return sorted(hits, key=lambda nc: -nc[1][1])


def evaluate(task: Task, initial: dict[str, Pose], final: dict[str, Pose],
             evidence: TrialEvidence | None = None) -> Outcome:
    """Judge ``final`` against ``task`` by the rules of the module docstring; ``initial`` holds
    the poses at the episode's start, ``evidence`` what the simulator saw (None: poses only).

    Every object in ``final`` (distractors too) must appear in ``initial``.
    """
    s = task.success
    metrics: dict[str, float] = {}
    failures: list[str] = []
    for name in final:
        if name not in initial:
            raise ValueError(f"evaluate: object {name!r} has a final pose but no initial one")
    moved = task.moved
    ev = evidence
    # 1, 2: protective stop, collision.
    if ev is not None:
        metrics["protective_stop"] = float(bool(ev.protective_stop))
        if ev.protective_stop:
            failures.append(f"protective stop: {ev.protective_stop}")
        others = [c[1] for n, c in ev.robot_contacts.items() if n != moved]
        metrics["collision_peak_force_n"] = max(others, default=0.0)
        for name, c in ev.robot_contacts.items():
            metrics[f"contact_peak_force_n.{name}"] = float(c[1])
        hits = collisions(task, ev.robot_contacts, s.collision_min_force_n)
        if hits:
            name, c = hits[0]
            part = f"{c[2]} " if len(c) > 2 else "robot "
            more = f" (+{len(hits) - 1} more)" if len(hits) > 1 else ""
            failures.append(f"collision: {part}touched {name} with {c[1]:.1f} N at t={c[0]:.2f} s "
                            f"(>= {s.collision_min_force_n:g} N){more}")
    # 3: scene intact.
    for name, (pos, quat) in final.items():
        tilt = tilt_deg(quat)
        metrics[f"tilt_deg.{name}"] = tilt
        if tilt > s.knocked_max_tilt_deg:
            failures.append(f"{name} knocked over (tilt {tilt:.0f} deg)")
        elif pos[2] < initial[name][0][2] - s.fallen_drop_m:
            failures.append(f"{name} fell off the table")
    # 4: nothing else pushed.
    pushed = {n: planar_distance_m(final[n][0], initial[n][0]) for n in final if n != moved}
    metrics["displaced_max_m"] = max(pushed.values(), default=0.0)
    worst = max(pushed, key=pushed.get, default=None)
    if worst is not None and pushed[worst] > s.disturbed_max_m:
        failures.append(f"displaced: {worst} pushed {pushed[worst]:.3f} m (> {s.disturbed_max_m:g} m)")
    # 5: upright.
    pos, quat = final[moved]
    if tilt_deg(quat) > s.upright_max_tilt_deg:
        failures.append(f"{moved} not upright (tilt {tilt_deg(quat):.0f} deg)")
    # 6, 7: released, at rest.
    if ev is not None:
        press = float(ev.touching_now.get(moved, 0.0))
        metrics["moved_contact_force_n"] = press
        if ev.grip_opening_m is not None:
            metrics["grip_opening_m"] = float(ev.grip_opening_m)
        if moved in ev.touching_now and press > s.released_max_force_n:
            failures.append(f"not released: the robot presses on {moved} with {press:.1f} N "
                            f"(> {s.released_max_force_n:g} N)")
        if moved in ev.speeds:
            v, w = ev.speeds[moved]
            metrics.update(moved_speed_mps=float(v), moved_angular_speed_radps=float(w))
            if v > s.rest_max_speed_mps or w > s.rest_max_angular_speed_radps:
                failures.append(f"not at rest: {moved} moves at {v:.3f} m/s, {w:.3f} rad/s "
                                f"(> {s.rest_max_speed_mps:g} m/s or {s.rest_max_angular_speed_radps:g} rad/s)")
    # 8: on the table.
    lift = abs(float(pos[2] - initial[moved][0][2]))
    metrics["moved_height_error_m"] = lift
    if lift > s.rest_tolerance_m:
        failures.append(f"{moved} not at rest on the table ({lift * 100:.1f} cm off)")
    # 9: the relation.
    ok, why, figures = relation_holds(task, initial, final)
    metrics.update(figures)
    if not ok:
        failures.append(why)
    return Outcome(not failures, failures[0] if failures else "", metrics, tuple(failures))


# ---------------------------------------------------------------- where the moved object should go

def goal_xy(task: Task, layout: Layout, workspace: Workspace | None = None, strict: bool = True) -> np.ndarray:
    """A table-plane point where putting the moved object down satisfies the relation.

    The expert carries the object there; the cluttered condition keeps distractors off
    the straight path to it. ``near``: beside the reference on the side facing the object
    (a short carry that does not pass over the reference), footprints a little apart;
    ``between``: the references' midpoint; ``farther``: the nearest point of the workspace
    that is ``farther_min_gain_m`` + a margin further from the reference. ``strict=False``
    returns the facing-side point of a ``near`` task even outside the workspace (the
    workspace-edge variant, whose goal is out of reach by design).
    """
    ws = workspace or load_workspace()
    moved = np.array(layout[task.moved][:2])
    r_moved = catalogue_entry(task.moved).footprint_radius_m
    refs = [np.array(layout[r][:2]) for r in task.references]
    if task.relation == "between":
        return (refs[0] + refs[1]) / 2.0
    if task.relation == "near":
        r_ref = catalogue_entry(task.references[0]).footprint_radius_m
        d = min(r_ref + r_moved + 0.025, task.success.near_max_distance_m - 0.02)
        base_angle = math.atan2(*(moved - refs[0])[::-1])
        # Prefer the facing side; turn away from it in small steps if that leaves the workspace.
        for turn in np.radians([0, 20, -20, 40, -40, 60, -60, 90, -90, 120, -120, 150, -150, 180]):
            p = refs[0] + d * np.array([math.cos(base_angle + turn), math.sin(base_angle + turn)])
            if ws.contains(p):
                return p
        if not strict:
            return refs[0] + d * np.array([math.cos(base_angle), math.sin(base_angle)])
        raise ValueError(f"{task.name}: no place beside {task.references[0]} inside the workspace")
    d0 = float(np.linalg.norm(moved - refs[0]))
    want = d0 + task.success.farther_min_gain_m + 0.02
    xs = np.linspace(*ws.place_x_m, 37)
    ys = np.linspace(*ws.place_y_m, 65)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    ok = np.linalg.norm(grid - refs[0], axis=1) >= want
    if not ok.any():
        raise ValueError(f"{task.name}: no place in the workspace {want:.2f} m from {task.references[0]}")
    cand = grid[ok]
    return cand[np.argmin(np.linalg.norm(cand - moved, axis=1))]
