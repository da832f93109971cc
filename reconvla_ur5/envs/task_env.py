"""``TaskEnv``: one task episode on the twin — scene for (task, condition, seed), observations,
actions sent the way the control loop sends them, the success verdict.

The env drives the twin through the same path as the control loop: ``robot.arm.Arm`` with
the sim cell's servo stream and safety layer (``configs/sim.toml``), one executed action
per decision (``decision_dt_s`` = 0.1 s, 12 or 13 servoL periods at 125 Hz). So a
demonstration recorded here is exactly what the loop would command for the same actions.

::

    env = TaskEnv(load_config())
    obs = env.reset("wipes_near_red_cup", "standard", seed=0)
    while not env.success():            # the full predicate: relation, released, at rest, no collision...
        obs = env.step(action)          # 7-D action (conventions.py); env.sent
    env.outcome()                       # tasks.Outcome: the first rule that failed, the figures
    env.close()

The twin runs on its simulated clock: physics advances only while an action streams, so
episodes are deterministic (same seed, same actions → same trajectory) and faster than
real time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reconvla_ur5.robot.arm import Arm, RobotState, Sent, make_arm, ticks_for_step
from reconvla_ur5.conventions import CAMERAS, state_from_tcp_pose
from reconvla_ur5.envs import conditions as cond
from reconvla_ur5.envs.expert import PrivilegedState
from reconvla_ur5.envs.objects import object_spec
from reconvla_ur5.twin.scene import SceneOptions
from reconvla_ur5.envs.tasks import Outcome, Pose, Task, TrialEvidence, evaluate, load_task, sample_layout


@dataclass(frozen=True)
class EnvObservation:
    """One observation: camera frames ``(H, W, 3)`` uint8 by name, the 8-D state
    (``reconvla_ur5.conventions``), the controller reading it came from, and the twin's clock (s)."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    robot: RobotState
    sim_time_s: float


class TaskEnv:
    """Episodes of the tasks under ``tasks/`` on a fresh twin per episode.

    ``config`` is a loop configuration (``reconvla_ur5.control.config.LoopConfig``, e.g.
    ``load_config()`` for ``configs/sim.toml``): its servo, kinematics, safety and loop timing
    are used as the control loop uses them. ``options`` is the nominal ``SceneOptions``; conditions vary it.
    """

    def __init__(self, config, options: SceneOptions | None = None, cameras=CAMERAS):
        self.config = config
        self.options = options if options is not None else SceneOptions()
        self.cameras = tuple(cameras)
        self.decision_dt_s = float(self.config.loop.decision_dt_s)
        self.twin = None
        self.arm: Arm | None = None
        self.task: Task | None = None
        self.last_outcome: Outcome | None = None   # the latest verdict of outcome() (or success())

    # ------------------------------------------------------------------ episode set-up
    def reset(self, task: str | Task, condition: str, seed: int, render: bool = True,
              q0=None) -> EnvObservation:
        """A fresh scene: the task's seeded layout, the condition's seeded draw, the arm at
        rest at ``q0`` (default: home)."""
        from reconvla_ur5.twin.twin import Twin

        self.close()
        self.task = task if isinstance(task, Task) else load_task(task)
        self.condition = cond.load_condition(condition).name
        self.seed = int(seed)
        self.layout = sample_layout(self.task, self.seed)
        self.draw = cond.draw_condition(self.condition, self.seed, self.task, self.layout)
        objects = [object_spec(n, *xyyaw) for n, xyyaw in self.layout.items()]
        objects += cond.distractor_specs(self.draw)
        cfg = self.config
        self.twin = Twin(objects=objects, options=cond.scene_options(self.draw, self.options),
                         clock="sim", control_rate_hz=cfg.servo.rate_hz,
                         **({} if q0 is None else {"q0": q0}))
        self.arm = make_arm(cfg, self.twin)
        self.arm.start()
        self.step_index = 0
        self.sent: Sent | None = None
        self.initial_poses = self.object_poses()
        self.last_outcome = None
        return self.observation(render)

    def close(self) -> None:
        """Free the twin (its renderers). The env can be reset again afterwards."""
        if self.twin is not None:
            self.twin.close()
        self.twin, self.arm = None, None

    # ------------------------------------------------------------------ reading
    @property
    def instruction(self) -> str:
        return self.task.instruction

    def object_poses(self) -> dict[str, Pose]:
        """Every object's ``(pos, quat_wxyz)`` in the base frame (task objects and distractors)."""
        return {n: self.twin.object_pose(n) for n in self.twin.object_names}

    def observation(self, render: bool = True) -> EnvObservation:
        """The controller's reading, its 8-D state and (``render``) the camera frames."""
        robot = self.arm.read()
        images = {c: self.twin.render(c) for c in self.cameras} if render else {}
        return EnvObservation(images, state_from_tcp_pose(robot.tcp_pose_base, robot.grip), robot,
                              self.twin.sim_time_s)

    def privileged_state(self, robot: RobotState | None = None) -> PrivilegedState:
        """Ground truth for the scripted expert: TCP, grip and every object's pose."""
        robot = robot if robot is not None else self.arm.read()
        return PrivilegedState(np.asarray(robot.tcp_pose_base, dtype=float), float(robot.grip), self.object_poses())

    # ------------------------------------------------------------------ acting
    def step(self, action, robot: RobotState | None = None, render: bool = True) -> EnvObservation:
        """Execute one 7-D action taken at ``robot`` (default: a fresh reading) for one decision.

        Raises ``robot.arm.RobotFault`` when the controller refuses (protective stop);
        ``self.sent`` holds what the safety layer let through.
        """
        robot = robot if robot is not None else self.arm.read()
        ticks = ticks_for_step(self.step_index, self.decision_dt_s, self.arm.servo.rate_hz)
        self.sent = self.arm.send_action(np.asarray(action, dtype=float), robot, ticks)
        self.step_index += 1
        return self.observation(render)

    # ------------------------------------------------------------------ judging
    def evidence(self, protective_stop: str | None = None) -> TrialEvidence:
        """What the twin saw since the reset: its contact log, what the robot touches now, the
        objects' speeds, the gripper's opening and the protective stop's cause (``protective_stop``
        overrides it; the twin's controller keeps the last cause until the next reset)."""
        tw = self.twin
        stop = tw.controller.protective_stop_reason if protective_stop is None else protective_stop
        return TrialEvidence(protective_stop=stop, robot_contacts=tw.robot_contacts(),
                             touching_now=tw.robot_touching(),
                             speeds={n: tw.object_speed(n) for n in tw.object_names},
                             grip_opening_m=tw.controller.grip_opening_m())

    def outcome(self, protective_stop: str | None = None) -> Outcome:
        """The task's verdict on the trial so far (``tasks.evaluate`` on the current poses and
        :meth:`evidence`): success only when every rule holds."""
        self.last_outcome = evaluate(self.task, self.initial_poses, self.object_poses(),
                                     self.evidence(protective_stop))
        return self.last_outcome

    def success(self) -> bool:
        """The full predicate alone; a control loop's ``done`` callback (false while the object
        is still held, moving, or after a collision or protective stop)."""
        return self.outcome().success
