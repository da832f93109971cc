"""The operator's recording session on an arm: drive (or hand-guide) the TCP, record episodes.

One decision every ``decision_dt_s`` (the dataset's rate, 10 Hz), as in the control loop:

1. the device's state and presses (and the panel's, :meth:`RecordingSession.submit`);
2. the arm's state and the latest frame of every camera (too old: the frame is not recorded);
3. the motion —
   - ``teleop``: the ramped twist (:class:`~reconvla_ur5.teleop.twist.TwistRamp`) as a 7-D
     action through ``Arm.send_action``: the safety layer's verdict, then a servoL stream at
     the robot's rate; recorded: the action actually sent (the target the stream reached
     relative to the state, ``conventions.action_from_target``), as the twin's expert
     demonstrations record the commanded target;
   - ``freedrive``: the controller's teach mode, the operator moves the arm by hand; recorded:
     the motion to the next decision's pose (there is no command), with the gripper command.
4. while an episode is being recorded, the frame (8-D state, images at the set's size, action).

An episode is saved whole when the operator stops it (:class:`EpisodeStore` commits it
atomically), or dropped on discard, on a robot fault and when the session ends with one open.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from reconvla_ur5.conventions import (
    action_from_target,
    state_from_tcp_pose,
    target_from_action,
)
from reconvla_ur5.envs.tasks import Task
from reconvla_ur5.robot.arm import Arm, RobotFault
from reconvla_ur5.teleop import devices as ev
from reconvla_ur5.teleop.config import TeleopConfig
from reconvla_ur5.teleop.episode_store import EpisodeStore
from reconvla_ur5.teleop.twist import TwistRamp

MODES = ("teleop", "freedrive")


@dataclass
class SessionStatus:
    """What the operator sees: the teleop state, the episode, the counts so far."""

    mode: str
    device: str
    task: str
    instruction: str
    recording: bool = False
    frames: int = 0
    deadman: bool = False
    speed_scale: float = 1.0
    twist: list[float] = field(default_factory=lambda: [0.0] * 6)
    grip_closed: bool = False
    label: str = ""
    counts: dict[str, int] = field(default_factory=dict)
    saved_this_session: int = 0
    saving: int = 0
    discarded: int = 0
    stale_frames: int = 0
    message: str = ""


class RecordingSession:
    """Record episodes of ``tasks`` on ``arm`` into ``store``; :meth:`run` until quit."""

    def __init__(self, arm: Arm, cameras: dict, store: EpisodeStore, tasks: list[Task], device, *,
                 mode: str, teleop: TeleopConfig, decision_dt_s: float, max_frame_age_s: float,
                 max_episodes: int | None = None, log=print):
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        if not tasks:
            raise ValueError("a recording session needs at least one task")
        self.arm, self.cameras, self.store, self.tasks, self.device = arm, cameras, store, tasks, device
        self.mode, self.decision_dt_s, self.max_frame_age_s = mode, decision_dt_s, max_frame_age_s
        self.max_episodes, self.log = max_episodes, log
        self.ramp = TwistRamp(teleop, decision_dt_s)
        self._task_index = 0
        self._grip = 0.0
        self._frames: list[dict] = []
        self._target = None    # teleop: the last target sent
        self._pending = None   # freedrive: the last decision's state, images and grip, awaiting its motion
        self._recording = False
        self._t_episode = 0.0
        self._panel: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._status = SessionStatus(mode, device.name, tasks[0].name, tasks[0].instruction,
                                     counts=store.counts(), speed_scale=self.ramp.speed_scale)
        self._stop_reason: str | None = None

    # -- from other threads (the panel, a signal handler) ------------------------------------
    def submit(self, event: str, label: str = "") -> None:
        """A press from the panel: one of :data:`devices.EVENTS`, or ``"label"`` with ``label``."""
        if event not in (*ev.EVENTS, "label"):
            raise ValueError(f"recording event: expected one of {[*ev.EVENTS, 'label']}, got {event!r}")
        self._panel.put((event, label))

    def interrupt(self, why: str) -> None:
        """End the session at the next decision (the open episode is dropped)."""
        self._stop_reason = why

    def status(self) -> SessionStatus:
        with self._lock:
            return SessionStatus(**{**self._status.__dict__, "counts": dict(self._status.counts),
                                    "twist": list(self._status.twist)})

    # -- the session ------------------------------------------------------------------------
    @property
    def task(self) -> Task:
        return self.tasks[self._task_index]

    def run(self) -> str:
        """Record until the operator quits, ``max_episodes`` are saved or the arm faults;
        returns why it ended. A :class:`RobotFault` is raised after the arm is left safe."""
        self.store.start_worker()
        self.arm.start()
        if self.mode == "freedrive":
            self.arm.teach_mode()
        self._say(f"ready: {self.mode} with {self.device.name}, task {self.task.name} — {self.task.instruction!r}")
        t_next = time.monotonic()
        try:
            while self._stop_reason is None:
                device = self.device.poll()
                for event, label in self._drain(device):
                    self._handle(event, label)
                if self._stop_reason is not None:
                    break
                state = self.arm.read()
                images = self._capture()
                t_next += self.decision_dt_s
                if self.mode == "teleop":
                    self.ramp.step(device)
                    # The target moves at the twist from where the last one was sent (the arm
                    # lags its target; re-basing on the measured pose would slow it down), so
                    # the action leads the state as the expert's and a policy's do.
                    base = state.tcp_pose_base if self._target is None else self._target
                    target, _ = target_from_action(base, self.ramp.action(self._grip))
                    # The stream fills the decision's time left, so the set's 10 fps is the arm's clock.
                    ticks = max(1, round((t_next - time.monotonic()) * self.arm.servo.rate_hz))
                    sent = self.arm.send_action(action_from_target(state.tcp_pose_base, target, self._grip),
                                                state, ticks)
                    self._target = sent.target_pose   # after the safety layer's clamp: no wind-up
                    reached = state.tcp_pose_base if sent.target_pose is None else sent.target_pose
                    self._add(state, images, action_from_target(state.tcp_pose_base, reached, self._grip))
                else:
                    self.arm.keepalive()   # teach mode arms the controller's watchdog: a dead recorder ends it
                    self.arm.command_grip(self._grip)
                    if self._pending is not None:   # the previous decision's motion, now known
                        before, its_images, grip = self._pending
                        self._add(before, its_images, action_from_target(before.tcp_pose_base, state.tcp_pose_base, grip))
                    self._pending = (state, images, self._grip) if self._recording else None
                    time.sleep(max(0.0, t_next - time.monotonic()))
                self._show(device)
                if time.monotonic() > t_next + self.decision_dt_s:   # fell behind (a slow save, a busy host)
                    t_next = time.monotonic()
        except RobotFault as err:
            self.ramp.stop()
            self._drop(f"robot fault: {err}")
            raise
        finally:
            if self._recording:
                self._drop(f"session ended ({self._stop_reason or 'error'})")
            if self.mode == "freedrive":
                try:
                    self.arm.end_teach_mode()
                except RobotFault as err:
                    self.log(f"record-demos: {err}")
        return self._stop_reason or "done"

    def _drain(self, device: ev.DeviceState):
        for event in device.events:
            yield event, ""
        while True:
            try:
                yield self._panel.get_nowait()
            except queue.Empty:
                return

    def _handle(self, event: str, label: str) -> None:
        if event == ev.GRIP:
            self._grip = 0.0 if self._grip >= 0.5 else 1.0
        elif event == ev.FASTER:
            self.ramp.faster()
        elif event == ev.SLOWER:
            self.ramp.slower()
        elif event == "label":
            with self._lock:
                self._status.label = label
        elif event == ev.NEXT_TASK:
            if self._recording:
                self._say("finish or discard the episode before changing the task")
            else:
                self._task_index = (self._task_index + 1) % len(self.tasks)
                self._say(f"task: {self.task.name} — {self.task.instruction!r}")
        elif event == ev.DISCARD:
            if self._recording:
                self._drop("discarded by the operator")
            else:
                self._say("no episode to discard")
        elif event == ev.RECORD:
            if self._recording:
                self._save()
            else:
                self._start()
        elif event == ev.QUIT:
            self._stop_reason = "quit by the operator"

    def _start(self) -> None:
        self._frames, self._pending, self._recording, self._t_episode = [], None, True, time.monotonic()
        with self._lock:
            self._status.stale_frames = 0
        self._say(f"recording {self.task.name} (episode {self.store.counts().get(self.task.name, 0) + 1} of this task)")

    def _drop(self, why: str) -> None:
        n = len(self._frames)
        self._frames, self._pending, self._recording = [], None, False
        with self._lock:
            self._status.discarded += 1
        self._say(f"episode dropped ({n} frames): {why}")

    def _save(self) -> None:
        frames, self._frames, self._pending, self._recording = self._frames, [], None, False
        if not frames:
            self._say("episode empty (no fresh frame): nothing saved")
            return
        task = self.task
        with self._lock:
            label, stale = self._status.label, self._status.stale_frames
            self._status.label = ""
            self._status.saved_this_session += 1
            saved = self._status.saved_this_session
        info = {"mode": f"{self.mode}:{self.device.name}" if self.mode == "teleop" else self.mode,
                "wall_s": round(time.monotonic() - self._t_episode, 3), "label": label, "stale_frames": stale}
        future = self.store.save(frames, task.name, task.instruction, info)
        self._say(f"saving episode of {task.name} ({len(frames)} frames)")
        future.add_done_callback(lambda f: self._on_saved(f, task, len(frames)))
        if self.max_episodes is not None and saved >= self.max_episodes:
            self._stop_reason = f"{saved} episodes saved"

    def _on_saved(self, future, task: Task, n_frames: int) -> None:
        if future.exception() is not None:
            self._say(f"SAVE FAILED, episode of {task.name} lost: {type(future.exception()).__name__}: "
                      f"{future.exception()}")
            return
        counts = self.store.counts()
        with self._lock:
            self._status.counts = counts
        self._say(f"saved episode {future.result()} ({n_frames} frames, {task.name}); "
                  f"{counts[task.name]} of this task in the set")

    def _capture(self) -> dict[str, np.ndarray] | None:
        """Every camera's latest frame at the set's size, or ``None`` if one is missing or old."""
        h, w = self.store.image_hw
        images = {}
        for name, cam in self.cameras.items():
            frame = cam.latest()
            if frame is None or cam.now_s() - frame.stamp_s > self.max_frame_age_s:
                return None
            image = frame.image
            if image.shape[:2] != (h, w):
                image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
            images[name] = image
        return images

    def _add(self, state, images, action: np.ndarray) -> None:
        if not self._recording:
            return
        if images is None:
            with self._lock:
                self._status.stale_frames += 1
            return
        frame = {"observation.state": state_from_tcp_pose(state.tcp_pose_base, state.grip).astype(np.float32),
                 "action": np.asarray(action, dtype=np.float32)}
        frame.update({f"observation.images.{c}": img for c, img in images.items()})
        self._frames.append(frame)

    def _show(self, device: ev.DeviceState) -> None:
        self._show_episode()
        with self._lock:
            s = self._status
            s.deadman, s.speed_scale, s.grip_closed = device.deadman, self.ramp.speed_scale, self._grip >= 0.5
            s.twist = [round(float(v), 4) for v in self.ramp.twist]
            s.saving = self.store.saving

    def _show_episode(self) -> None:
        with self._lock:
            s = self._status
            s.task, s.instruction, s.recording, s.frames = self.task.name, self.task.instruction, self._recording, len(self._frames)

    def _say(self, message: str) -> None:
        self._show_episode()
        with self._lock:
            self._status.message = message
        self.log(f"record-demos: {message}")
