"""The MuJoCo UR5 twin: model and data, physics stepping, the two clocks, rendering.

::

    twin = Twin(objects=[ObjectSpec(...)], clock="sim", control_rate_hz=ur5.CONTROL_RATE_HZ["e"])
    twin.control   # TwinRTDEControl  (ur_rtde RTDEControlInterface names)
    twin.receive   # TwinRTDEReceive  (RTDEReceiveInterface)
    twin.dashboard # TwinDashboard    (DashboardClient)
    twin.gripper   # TwinGripper      (Robotiq 2F-85 socket driver shape)
    twin.render("scene" | "wrist") -> (H, W, 3) uint8
    twin.object_pose(name) -> (pos (3,), quat_wxyz (4,));  twin.set_object_pose(name, pos, quat_wxyz)
    twin.reset(q0=HOME_Q_RAD, object_poses={name: (pos, quat_wxyz)}, grip_opening_m=0.085)
    twin.object_names; twin.in_contact(body_a, body_b)   # e.g. ("cube", "gripper/finger_left")
    twin.robot_contacts() -> {name: RobotContact(first_time_s, peak_force_n, part)}  # since the reset
    twin.robot_touching() -> {name: normal_force_n}          # what the robot touches now
    twin.object_speed(name) -> (linear m/s, angular rad/s)
    twin.sleep(dt_s); twin.wait_until(sim_time_s); twin.wait_for(predicate, timeout_s); twin.sim_time_s
    twin.press_emergency_stop(); twin.release_emergency_stop(); twin.close()
    twin.apply_external_wrench(force_n, torque_nm=(0, 0, 0)); twin.clear_external_wrench()  # a hand's push
    twin.control.teachMode(); twin.control.endTeachMode()   # freedrive: the arm yields to the push
    twin.controller          # the Controller (state, ProtectiveStopLimits, stop_reason) — read, don't drive

Clocks. ``clock="sim"``: physics advances only inside calls that wait — ``waitPeriod``
runs it to the end of the period, a blocking ``moveL`` until the move is done,
``twin.sleep(dt)`` for ``dt`` — so runs are deterministic (bitwise, same commands → same
trajectory) and faster than real time. ``clock="wall"``: a background thread steps
physics in real time; every public method takes one lock, so the twin may be driven
from several threads (``twin.server`` does). Call ``close()`` (or use ``with``) to stop
the thread. Frames: world = UR base frame (``constants``).

Controller modes. ``Twin(..., precise=False)`` (the default) runs the controller's fast paths
(``controller.Controller``): the same control law, protective stops at the same physics step
(within one servo period where a Cartesian target's IK is involved), the same contact log, and
trajectories equal to ``precise=True``'s — the per-step reference code — within the tolerances
``tests/twin/test_fast_controller.py`` states (0.1 mm; measured differences are ~1e-5 m or less).
"""

from __future__ import annotations

import os
import threading
import time
from typing import Callable, Mapping, NamedTuple, Sequence

import mujoco
import numpy as np

from reconvla_ur5.conventions import CAMERAS
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin import scene
from reconvla_ur5.twin.controller import (
    Controller,
    ProtectiveStopLimits,
    validate_vector,
)

CLOCKS = ("sim", "wall")


class RobotContact(NamedTuple):
    """What the robot (an arm link or the gripper) did to one touched body since the reset:
    the sim time of the first contact (s), the peak normal force (N, summed over that body's
    contact points in one physics step) and the robot part (``scene.ARM_BODIES`` or
    ``"gripper"``) that pressed hardest at the peak."""

    first_time_s: float
    peak_force_n: float
    part: str


class Twin:
    """A simulated UR5 cell. ``model``: a compiled scene to share between twins (it is
    never modified); otherwise one is built from ``objects`` and ``options``."""

    def __init__(self, model: mujoco.MjModel | None = None, *, objects: Sequence[scene.ObjectSpec] = (),
                 options: scene.SceneOptions = scene.SceneOptions(), clock: str = "sim",
                 control_rate_hz: float = ur5.CONTROL_RATE_HZ["e"],
                 limits: ProtectiveStopLimits | None = None, q0: Sequence[float] = C.HOME_Q_RAD,
                 precise: bool = False):
        from reconvla_ur5.twin.backend import TwinDashboard, TwinGripper, TwinRTDEControl, TwinRTDEReceive

        if clock not in CLOCKS:
            raise ValueError(f"Twin: clock must be one of {CLOCKS}, got {clock!r}")
        if control_rate_hz not in ur5.CONTROL_RATE_HZ.values():
            raise ValueError(f"Twin: control_rate_hz must be a UR servo rate {ur5.CONTROL_RATE_HZ}, "
                             f"got {control_rate_hz}")
        self.model = model if model is not None else scene.build_scene(objects, options)
        self.data = mujoco.MjData(self.model)
        self.clock = clock
        self.control_rate_hz = float(control_rate_hz)
        self.dt_s = float(self.model.opt.timestep)
        self.image_size = tuple(options.image_size)
        self.controller = Controller(self.model, self.data, limits, precise=precise)
        self.lock = threading.RLock()
        self._cond = threading.Condition(self.lock)
        self._renderer: mujoco.Renderer | None = None
        self._object_names = [self.model.body(b).name for b in range(self.model.nbody)
                              if self.model.body_jntnum[b] == 1
                              and self.model.jnt_type[self.model.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE]
        self._closing = False
        self._thread: threading.Thread | None = None
        self.reset(q0)
        self.control = TwinRTDEControl(self)
        self.receive = TwinRTDEReceive(self)
        self.dashboard = TwinDashboard(self)
        self.gripper = TwinGripper(self)
        if clock == "wall":
            self._thread = threading.Thread(target=self._run_wall_clock, name="twin-physics", daemon=True)
            self._thread.start()

    # --- lifecycle ---------------------------------------------------------------------
    def reset(self, q0: Sequence[float] = C.HOME_Q_RAD,
              object_poses: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None,
              grip_opening_m: float = C.GRIPPER_STROKE_M) -> None:
        """Back to time 0: arm at ``q0`` at rest, objects at their model poses unless given in
        ``object_poses`` (name → (pos, quat_wxyz)), gripper at ``grip_opening_m``, safety normal,
        program running. Gripper activation survives (the real one stays activated)."""
        q0 = np.asarray(q0, float)
        if q0.shape != (6,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"Twin.reset: q0 must be 6 finite joint angles (rad), got {q0}")
        if not 0.0 <= grip_opening_m <= C.GRIPPER_STROKE_M:
            raise ValueError(f"Twin.reset: grip_opening_m must be in [0, {C.GRIPPER_STROKE_M}], got {grip_opening_m}")
        poses = {name: self._checked_pose(name, pos, quat) for name, (pos, quat) in (object_poses or {}).items()}
        with self.lock:
            mujoco.mj_resetData(self.model, self.data)
            ctl = self.controller
            self.data.qpos[ctl.qadr] = q0
            self.data.qpos[ctl.finger_qadr] = grip_opening_m / 2
            for name, (pos, quat) in poses.items():
                self._write_object_pose(name, pos, quat)
            mujoco.mj_forward(self.model, self.data)
            ctl.reset(q0)
            self._wall_anchor = (time.monotonic(), self.data.time)
            self._cond.notify_all()

    def close(self) -> None:
        """Stop the wall-clock thread and free the renderer."""
        self._closing = True
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None

    def __enter__(self) -> "Twin":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- time ----------------------------------------------------------------------------
    @property
    def sim_time_s(self) -> float:
        """Simulated time since the last reset (s); ur_rtde's ``getTimestamp``."""
        return float(self.data.time)

    def _step(self) -> None:
        ctl = self.controller
        ctl.tick(self.dt_s)
        mujoco.mj_step(self.model, self.data)
        ctl.after_step(self.dt_s)

    def _run_until(self, limit_s: float) -> None:
        """Sim clock: ``_step`` while the clock reads below ``limit_s`` (``Controller.run_until``:
        the same steps, without a Python round trip per step through here)."""
        self.controller.run_until(limit_s, self.dt_s)

    def wait_for(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Let physics run until ``done()`` (checked under the lock) or ``timeout_s`` of
        simulated time passes; returns ``done()``. In the sim clock this steps physics here."""
        with self.lock:
            deadline = self.data.time + timeout_s
            if self.clock == "sim":
                while not done() and self.data.time < deadline - 1e-9:
                    self._step()
                return done()
            while not done() and self.data.time < deadline - 1e-9:
                if self._closing:
                    break
                self._cond.wait(timeout=0.05)
            return done()

    def sleep(self, dt_s: float) -> None:
        """Let ``dt_s`` seconds pass on the twin's clock (simulated or real)."""
        if not (np.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"Twin.sleep: dt_s must be finite and >= 0, got {dt_s}")
        with self.lock:
            end = self.data.time + dt_s
        self.wait_until(end)

    def wait_until(self, sim_time_s: float) -> None:
        """Let physics run until the simulated clock reads ``sim_time_s``."""
        with self.lock:
            remaining = sim_time_s - self.data.time
            if remaining > 0 and self.clock == "sim":
                # Stepping stops at the first step at or past the target (steps are 2 ms).
                self._run_until(sim_time_s - 1e-9)
                return
        if remaining > 0:
            self.wait_for(lambda: self.data.time >= sim_time_s - 1e-9, remaining + self.dt_s)

    def _run_wall_clock(self) -> None:
        """Background thread: keep simulated time on the wall clock (dropping lag over 0.1 s)."""
        while not self._closing:
            with self.lock:
                wall0, sim0 = self._wall_anchor
                target = sim0 + (time.monotonic() - wall0)
                steps = 0
                while self.data.time + 0.5 * self.dt_s < target and steps < 25:
                    self._step()
                    steps += 1
                if target - self.data.time > 0.1:
                    self._wall_anchor = (time.monotonic(), self.data.time)
                self._cond.notify_all()
                ahead = self.data.time - target
            time.sleep(max(ahead, 0.0) + 0.25 * self.dt_s)

    # --- emergency stop (the red button on the teach pendant) -------------------------
    def press_emergency_stop(self) -> None:
        """Robot emergency stop: arm frozen and powered off, safety mode 7."""
        with self.lock:
            self.controller.emergency_stop()

    def release_emergency_stop(self) -> None:
        """Twist the button back out; recover with dashboard powerOn, brakeRelease, reuploadScript."""
        with self.lock:
            self.controller.estop_pressed = False

    # --- an operator's hand on the tool ----------------------------------------------------
    def apply_external_wrench(self, force_n: Sequence[float],
                              torque_nm: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Push the arm at the TCP as a hand on the tool does: ``force_n`` (N) and ``torque_nm``
        (N·m, about the TCP), 3 values each in the base frame. It acts from the next physics step
        until replaced, ``clear_external_wrench`` or ``reset``, in teach mode (the arm yields) and
        out of it (the servos hold against it). Any thread may call it (the twin's lock)."""
        force = validate_vector(force_n, 3, "Twin.apply_external_wrench force_n")
        torque = validate_vector(torque_nm, 3, "Twin.apply_external_wrench torque_nm")
        with self.lock:
            self.controller.set_push(np.concatenate([force, torque]))

    def clear_external_wrench(self) -> None:
        """Let go: no external wrench from the next physics step on."""
        with self.lock:
            self.controller.set_push(None)

    # --- objects -------------------------------------------------------------------------
    @property
    def object_names(self) -> list[str]:
        return list(self._object_names)

    def _free_joint(self, name: str):
        if name not in self._object_names:
            raise ValueError(f"Twin: no object named {name!r}; objects: {self._object_names}")
        return self.model.joint(name)

    def _checked_pose(self, name, pos, quat_wxyz) -> tuple[np.ndarray, np.ndarray]:
        """(pos, unit quat) of a known object, or a ValueError naming what is wrong."""
        self._free_joint(name)
        try:
            pos, quat = np.asarray(pos, float), np.asarray(quat_wxyz, float)
        except (TypeError, ValueError):
            raise ValueError(f"Twin: pose of {name!r} must be numbers, got {pos!r}, {quat_wxyz!r}") from None
        if pos.shape != (3,) or quat.shape != (4,) or not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            raise ValueError(f"Twin: pose of {name!r} must be pos (3) and quat_wxyz (4) finite, got {pos}, {quat}")
        if np.linalg.norm(quat) < 1e-9:
            raise ValueError(f"Twin: quat_wxyz of {name!r} is zero")
        return pos, quat / np.linalg.norm(quat)

    def _write_object_pose(self, name, pos, quat_wxyz) -> None:
        pos, quat = self._checked_pose(name, pos, quat_wxyz)
        joint = self._free_joint(name)
        adr, dadr = joint.qposadr[0], joint.dofadr[0]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = quat
        self.data.qvel[dadr:dadr + 6] = 0.0

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), orientation quaternion wxyz (4,)) of an object in the base frame."""
        with self.lock:
            adr = self._free_joint(name).qposadr[0]
            return self.data.qpos[adr:adr + 3].copy(), self.data.qpos[adr + 3:adr + 7].copy()

    def set_object_pose(self, name: str, pos: Sequence[float], quat_wxyz: Sequence[float] = (1, 0, 0, 0)) -> None:
        """Teleport an object (velocity zeroed)."""
        with self.lock:
            self._write_object_pose(name, pos, quat_wxyz)
            mujoco.mj_forward(self.model, self.data)

    def in_contact(self, body_a: str, body_b: str) -> bool:
        """Whether any geom of body ``body_a`` touches one of ``body_b`` (names as in the model)."""
        with self.lock:
            a, b = self.model.body(body_a).id, self.model.body(body_b).id
            ncon = self.data.ncon
            bodies = self.model.geom_bodyid[self.data.contact.geom[:ncon]]
            return bool(np.any(((bodies[:, 0] == a) & (bodies[:, 1] == b))
                               | ((bodies[:, 0] == b) & (bodies[:, 1] == a))))

    def robot_contacts(self) -> dict[str, RobotContact]:
        """Every non-robot body the robot touched since the reset (``Controller.contact_log``,
        updated every physics step), by name: an object's name, ``table`` or ``floor``."""
        with self.lock:
            return {name: RobotContact(*entry) for name, entry in self.controller.contact_log.items()}

    def robot_touching(self) -> dict[str, float]:
        """What the robot touches now: touched name → total normal force (N) at this instant."""
        with self.lock:
            ctl, ncon = self.controller, self.data.ncon
            out: dict[str, float] = {}
            if ncon == 0:
                return out
            geoms = self.data.contact.geom[:ncon]
            is_robot = ctl.robot_geom[geoms]
            f6 = np.zeros(6)
            for i in np.flatnonzero(is_robot[:, 0] != is_robot[:, 1]):
                mujoco.mj_contactForce(self.model, self.data, int(i), f6)
                name = ctl.touched_name[geoms[i, 0] if is_robot[i, 1] else geoms[i, 1]]
                out[name] = out.get(name, 0.0) + float(f6[0])
            return out

    def object_speed(self, name: str) -> tuple[float, float]:
        """(linear speed m/s, angular speed rad/s) of an object, from its free joint's velocity."""
        with self.lock:
            dadr = self._free_joint(name).dofadr[0]
            v = self.data.qvel[dadr:dadr + 6]
            return float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))

    # --- rendering -------------------------------------------------------------------------
    def render(self, camera: str = "scene") -> np.ndarray:
        """An RGB frame (H, W, 3) uint8 from camera ``scene`` or ``wrist`` at the scene's image size.
        Any thread may call it (one renderer per twin, behind the lock)."""
        if camera not in CAMERAS:
            raise ValueError(f"Twin.render: camera must be one of {CAMERAS}, got {camera!r}")
        with self.lock:
            if self._renderer is None:
                height, width = self.image_size
                self._renderer = mujoco.Renderer(self.model, height, width)
            self._renderer.update_scene(self.data, camera=camera)
            frame = self._renderer.render()
            _release_gl_context()
            return frame


def _release_gl_context() -> None:
    """Unbind the EGL context from this thread so that another thread may render or free it
    (an EGL context is current in at most one thread; ``Renderer.render`` re-binds it)."""
    if os.environ.get("MUJOCO_GL") == "egl":
        from mujoco import egl

        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE,
                               egl.EGL.EGL_NO_CONTEXT)
