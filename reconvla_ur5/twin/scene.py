"""Build the twin's MuJoCo scene at run time: UR5 from the URDF, gripper, table, objects, cameras.

The UR5 comes from example-robot-data's URDF (``reconvla_ur5.robot.ur5.urdf_path()``),
the same file Pinocchio loads, through ``mujoco.MjSpec`` once a ``<mujoco><compiler …/>``
block is injected (collision meshes only, ``fusestatic="false"`` so that the URDF's
``tool0`` and ``base`` links survive as bodies). Both libraries therefore share one
kinematic model. The gripper is ``sim/gripper_2f85.xml`` attached at ``tool0``.

Frames and constants: ``reconvla_ur5.twin.constants`` (world frame = the UR base frame;
table top at z = 0). Public API::

    ObjectSpec(name, shape, size, mass_kg, rgba, pos, yaw_rad=0.0, friction=1.0)
    SceneOptions(image_size=(128, 128), light_diffuse_scale=1.0, light_dir=..., ...)
    build_spec(objects, options) -> mujoco.MjSpec     # to add task-specific extras, then .compile()
    build_scene(objects, options) -> mujoco.MjModel   # = build_spec(...).compile()

Names in the compiled model: arm joints/actuators ``reconvla_ur5.robot.ur5.JOINT_NAMES``;
bodies ``tool0``, ``gripper/gripper_base``, ``gripper/finger_left``/``finger_right``; site
``gripper/tcp`` (fingertips' centre); each object a free body, its geom and its free joint
all named by ``ObjectSpec.name``; geom ``table``; cameras ``scene`` and ``wrist``.
Collision bits: robot geoms ``contype=2, conaffinity=3``, everything else ``contype=1,
conaffinity=3``: all pairs collide, the arm with itself too (but for parent-child links and
the two fingers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np

from reconvla_ur5.files import REPO_ROOT
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin import constants as C

SIM_ASSETS_DIR = REPO_ROOT / "sim"
GRIPPER_XML = SIM_ASSETS_DIR / "gripper_2f85.xml"
GRIPPER_PREFIX = "gripper/"
TCP_SITE = GRIPPER_PREFIX + "tcp"
GRIPPER_BASE_BODY = GRIPPER_PREFIX + "gripper_base"
FINGER_JOINTS = (GRIPPER_PREFIX + "finger_left", GRIPPER_PREFIX + "finger_right")
FINGER_BODIES = FINGER_JOINTS  # each finger body and its slide joint share the name
GRIPPER_ACTUATOR = GRIPPER_PREFIX + "finger"
ARM_BODIES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
              "wrist_2_link", "wrist_3_link")

# Arm position servos (N·m/rad, N·m·s/rad): stiff enough for ≤1 mm tracking, damping near
# critical for each joint's inertia plus its armature (the reflected rotor, rotor·gear²).
_ARM_KP = (6000.0, 6000.0, 4000.0, 1000.0, 1000.0, 600.0)
_ARM_KV = (350.0, 350.0, 200.0, 30.0, 30.0, 15.0)
_ARM_ARMATURE = (0.2, 0.2, 0.1, 0.02, 0.02, 0.02)

_ROBOT_CONTYPE, _ROBOT_CONAFFINITY = 2, 3
_ENV_CONTYPE, _ENV_CONAFFINITY = 1, 3


@dataclass(frozen=True)
class ObjectSpec:
    """One rigid tabletop object (a free body).

    ``size``: box half-extents ``(hx, hy, hz)`` or cylinder ``(radius, half_height)``, metres.
    ``pos``: the object centre in the base frame (metres; the table top is z = 0, so an
    object resting on the table has ``z = half height``; ``resting_z`` gives it).
    ``yaw_rad``: rotation about z. ``rgba`` in [0, 1]. ``friction``: sliding coefficient.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    mass_kg: float
    rgba: tuple[float, float, float, float]
    pos: tuple[float, float, float]
    yaw_rad: float = 0.0
    friction: float = 1.0

    def __post_init__(self) -> None:
        want = {"box": 3, "cylinder": 2}
        if self.shape not in want:
            raise ValueError(f"ObjectSpec {self.name!r}: shape must be 'box' or 'cylinder', got {self.shape!r}")
        if len(self.size) != want[self.shape] or not all(math.isfinite(s) and s > 0 for s in self.size):
            raise ValueError(f"ObjectSpec {self.name!r}: size must be {want[self.shape]} positive metres "
                             f"for a {self.shape}, got {self.size}")
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise ValueError(f"ObjectSpec {self.name!r}: mass_kg must be > 0, got {self.mass_kg}")
        if len(self.rgba) != 4 or not all(0.0 <= c <= 1.0 for c in self.rgba):
            raise ValueError(f"ObjectSpec {self.name!r}: rgba must be 4 values in [0, 1], got {self.rgba}")
        if len(self.pos) != 3 or not all(math.isfinite(p) for p in self.pos):
            raise ValueError(f"ObjectSpec {self.name!r}: pos must be 3 finite metres, got {self.pos}")
        if not (math.isfinite(self.yaw_rad) and math.isfinite(self.friction) and self.friction > 0):
            raise ValueError(f"ObjectSpec {self.name!r}: yaw_rad must be finite and friction > 0")

    @property
    def half_height_m(self) -> float:
        return self.size[2] if self.shape == "box" else self.size[1]

    @property
    def resting_z(self) -> float:
        """Centre height of the object standing on the table top."""
        return self.half_height_m


@dataclass(frozen=True)
class SceneOptions:
    """Rendering and appearance knobs (the shift conditions vary these).

    ``image_size`` is (height, width). Camera offsets move the ``scene`` camera from its
    nominal pose: a translation in the base frame (metres) and Euler angles (degrees, MuJoCo
    ``"XYZ"``: fixed axes) about the camera's own axes — x = image right (tilt), y = image
    up (pan), z = out of the lens, backwards (roll). ``light_dir`` is the key light's direction (base
    frame); ``light_diffuse_scale`` multiplies its brightness.
    """

    image_size: tuple[int, int] = C.IMAGE_SIZE
    light_diffuse_scale: float = 1.0
    light_dir: tuple[float, float, float] = C.LIGHT_DIR
    light_ambient: tuple[float, float, float] = (0.25, 0.25, 0.25)
    scene_camera_offset_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scene_camera_offset_euler_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    table_rgba: tuple[float, float, float, float] = C.TABLE_RGBA
    floor_rgba: tuple[float, float, float, float] = C.FLOOR_RGBA
    shadowsize: int = C.SHADOW_SIZE
    offsamples: int = 0
    cast_shadows: bool = C.CAST_SHADOWS

    def __post_init__(self) -> None:
        if len(self.image_size) != 2 or not all(isinstance(v, int) and 8 <= v <= 4096 for v in self.image_size):
            raise ValueError("SceneOptions.image_size must be (height, width) ints in [8, 4096], "
                             f"got {self.image_size}")
        if not (math.isfinite(self.light_diffuse_scale) and self.light_diffuse_scale >= 0):
            raise ValueError(f"SceneOptions.light_diffuse_scale must be >= 0, got {self.light_diffuse_scale}")
        if np.linalg.norm(self.light_dir) < 1e-9:
            raise ValueError("SceneOptions.light_dir must be a non-zero 3-vector")


def _lookat_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion (wxyz) of a MuJoCo camera at ``pos`` looking at ``target`` (camera looks along -z)."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    mat = np.column_stack([x, y, -fwd])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.ravel())
    return quat


def _euler_deg_quat(euler_deg) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.radians(euler_deg), "XYZ")
    return quat


def _load_ur5() -> mujoco.MjSpec:
    """The URDF as an MjSpec: collision meshes, kinematics exactly as written in the file."""
    text = ur5.urdf_path().read_text()
    meshdir = ur5.description_dir() / "meshes" / "ur5" / "collision"
    block = (f'<mujoco><compiler meshdir="{meshdir}" strippath="true" discardvisual="true" '
             f'fusestatic="false"/></mujoco>')
    head_end = text.index(">", text.index("<robot")) + 1
    return mujoco.MjSpec.from_string(text[:head_end] + block + text[head_end:])


def build_spec(objects: Sequence[ObjectSpec] = (), options: SceneOptions = SceneOptions()) -> mujoco.MjSpec:
    """The whole scene as an editable MjSpec (compile it, or add task extras first)."""
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise ValueError(f"build_scene: object names must be unique, got {names}")
    reserved = {"table", "floor", "world", *ARM_BODIES, "base_link", "tool0", "base", "ee_link"}
    for n in names:
        if n in reserved or n.startswith(GRIPPER_PREFIX) or not n:
            raise ValueError(f"build_scene: object name {n!r} is empty or reserved")

    spec = _load_ur5()
    spec.modelname = "reconvla_ur5_twin"
    spec.option.timestep = C.PHYSICS_DT_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0

    # --- robot: placement, collision bits, gravity compensation, servos --------------
    base_link = spec.body("base_link")
    base_link.pos = C.BASE_LINK_POS_M
    base_link.quat = [math.cos(C.BASE_LINK_YAW_RAD / 2), 0.0, 0.0, math.sin(C.BASE_LINK_YAW_RAD / 2)]
    for geom in list(spec.geoms):
        if geom.parent.name == "ee_link":  # URDF placeholder cube inside the flange
            spec.delete(geom)
            continue
        geom.name = f"{geom.parent.name}_collision"
        geom.contype, geom.conaffinity = _ROBOT_CONTYPE, _ROBOT_CONAFFINITY
        geom.rgba = [0.72, 0.74, 0.78, 1.0]
    for body_name in ARM_BODIES:
        spec.body(body_name).gravcomp = 1.0
    for i, jname in enumerate(ur5.JOINT_NAMES):
        joint = spec.joint(jname)
        joint.armature = _ARM_ARMATURE[i]
        joint.damping = [0.5, 0.0, 0.0]
        act = spec.add_actuator(name=jname, target=jname, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=_ARM_KP[i], kv=_ARM_KV[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = list(joint.actfrcrange)  # the URDF's effort limits (150 / 28 N·m)

    gripper = mujoco.MjSpec.from_file(str(GRIPPER_XML))
    spec.body("tool0").add_frame().attach_body(gripper.body("gripper_base"), GRIPPER_PREFIX, "")
    # The arm collides with itself (MuJoCo already skips parent-child pairs); the two fingers
    # meet when closed on nothing, which is no collision.
    spec.add_exclude(bodyname1=FINGER_BODIES[0], bodyname2=FINGER_BODIES[1])
    wrist_cam = spec.body(GRIPPER_BASE_BODY).add_camera(name="wrist")
    wrist_cam.pos = C.WRIST_CAMERA_POS_M
    wrist_cam.quat = _lookat_quat(C.WRIST_CAMERA_POS_M, C.WRIST_CAMERA_TARGET_M, up=(0.0, 1.0, 0.0))
    wrist_cam.fovy = C.WRIST_CAMERA_FOVY_DEG

    # --- cell: floor, table, light, scene camera --------------------------------------
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05],
                   pos=[0, 0, -C.TABLE_HEIGHT_M], rgba=list(options.floor_rgba),
                   contype=_ENV_CONTYPE, conaffinity=_ENV_CONAFFINITY)
    hx, hy = C.TABLE_HALF_EXTENTS_XY_M
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                   size=[hx, hy, C.TABLE_THICKNESS_M / 2],
                   pos=[*C.TABLE_CENTER_XY_M, -C.TABLE_THICKNESS_M / 2], rgba=list(options.table_rgba),
                   friction=[1.0, 0.01, 0.001], contype=_ENV_CONTYPE, conaffinity=_ENV_CONAFFINITY)
    leg_h = (C.TABLE_HEIGHT_M - C.TABLE_THICKNESS_M) / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            world.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.025, 0.025, leg_h],
                           pos=[C.TABLE_CENTER_XY_M[0] + sx * (hx - 0.05), sy * (hy - 0.05),
                                -C.TABLE_THICKNESS_M - leg_h],
                           rgba=list(options.table_rgba), contype=0, conaffinity=0)
    light_dir = np.asarray(options.light_dir, float)
    light_dir /= np.linalg.norm(light_dir)
    world.add_light(name="key", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, dir=light_dir,
                    pos=-2.0 * light_dir, castshadow=options.cast_shadows,
                    diffuse=list(np.asarray(C.LIGHT_DIFFUSE) * options.light_diffuse_scale),
                    specular=[0.2, 0.2, 0.2])
    spec.visual.headlight.ambient = list(options.light_ambient)
    spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
    spec.visual.quality.shadowsize = options.shadowsize
    spec.visual.quality.offsamples = options.offsamples
    h, w = options.image_size
    spec.visual.global_.offheight = max(h, 480)
    spec.visual.global_.offwidth = max(w, 640)

    cam_pos = np.asarray(C.SCENE_CAMERA_POS_M) + np.asarray(options.scene_camera_offset_pos)
    cam_quat = np.zeros(4)
    mujoco.mju_mulQuat(cam_quat, _lookat_quat(C.SCENE_CAMERA_POS_M, C.SCENE_CAMERA_TARGET_M),
                       _euler_deg_quat(options.scene_camera_offset_euler_deg))
    world.add_camera(name="scene", pos=cam_pos, quat=cam_quat, fovy=C.SCENE_CAMERA_FOVY_DEG)

    # --- objects ------------------------------------------------------------------------
    for obj in objects:
        body = world.add_body(name=obj.name, pos=list(obj.pos),
                              quat=[math.cos(obj.yaw_rad / 2), 0.0, 0.0, math.sin(obj.yaw_rad / 2)])
        body.add_freejoint(name=obj.name)
        gtype = mujoco.mjtGeom.mjGEOM_BOX if obj.shape == "box" else mujoco.mjtGeom.mjGEOM_CYLINDER
        size = list(obj.size) + [0.0] * (3 - len(obj.size))
        body.add_geom(name=obj.name, type=gtype, size=size, mass=obj.mass_kg, rgba=list(obj.rgba),
                      friction=[obj.friction, 0.01, 0.001], condim=4,
                      solref=[0.005, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0],  # stiff: mm, not cm, of give
                      contype=_ENV_CONTYPE, conaffinity=_ENV_CONAFFINITY)
    return spec


def build_scene(objects: Sequence[ObjectSpec] = (), options: SceneOptions = SceneOptions()) -> mujoco.MjModel:
    """Compile the scene: UR5 + gripper + table + ``objects`` (each a free body named by its name)."""
    return build_spec(objects, options).compile()

