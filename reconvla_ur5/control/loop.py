"""The control loop: the paper's Algorithms 1 and 2 in a receding-horizon loop around an arm.

Each executed action is one step::

    state  ← arm.read()
    if no actions are queued:                    (every ``actions_per_decision`` steps)
        obs ← latest frames (older than max_frame_age_s → hold) + 8-D state + instruction
        decision ← decide(obs)                   Algorithm 1: sample K, score, select
        queue the first actions_per_decision actions of the chosen chunk
    if gate(state) is unsafe:                    Algorithm 2: SMD on the current state
        arm.halt()  (servoStop / stopL — never a protective stop); wait for the operator
    arm.send_action(next action)                 safety layer, then servoL at the robot's rate

The loop knows nothing about which robot, policy or cell it runs: those come built from the
configuration (:mod:`reconvla_ur5.control.build`). Every step is recorded
(:class:`~reconvla_ur5.control.records.StepRecord`); the episode always ends through
``arm.close()`` — ``servoStop()`` then ``stopScript()`` — whatever happened, a signal
(:class:`Interrupted`) included.
"""

from __future__ import annotations

import math
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from reconvla_ur5.control import records as rec
from reconvla_ur5.control.config import LoopTiming
from reconvla_ur5.control.operator import (
    Answer,
    DecisionView,
    LoopStatus,
    OperatorChannel,
    Request,
)
from reconvla_ur5.control.records import (
    EpisodeResult,
    EpisodeWriter,
    StepRecord,
    aggregate,
)
from reconvla_ur5.control.watchdog import Watchdog
from reconvla_ur5.conventions import state_from_tcp_pose
from reconvla_ur5.policy.noise import SeededNoise
from reconvla_ur5.policy.protocol import (
    Candidates,
    Generator,
    Observation,
    Policy,
    PolicyTimeout,
)
from reconvla_ur5.reliability.cqr import features
from reconvla_ur5.reliability.selection import select
from reconvla_ur5.robot.arm import Arm, RobotFault, RobotState, Sent, ticks_for_step
from reconvla_ur5.robot.safety import UnsafeCommand

if TYPE_CHECKING:
    from reconvla_ur5.reliability.cqr import CQR
    from reconvla_ur5.reliability.smd import SMD


@dataclass(frozen=True)
class Reliability:
    """The reliability layer as the loop runs it: selection ``mode`` over ``k`` candidates,
    the CQR model that scores them (required in ``cqr`` mode, recorded in every mode when
    given), and the SMD statistics with ``smd_threshold`` that make the gate, active when
    ``gate_enabled``."""

    mode: str
    k: int
    cqr: CQR | None = None
    smd: SMD | None = None
    smd_threshold: float | None = None
    gate_enabled: bool = True

    def __post_init__(self):
        if self.mode == "cqr" and self.cqr is None:
            raise ValueError("mode 'cqr' needs a calibrated CQR model ([reliability] cqr)")
        if self.gate_enabled and (self.smd is None or self.smd_threshold is None):
            raise ValueError("the SMD gate needs SMD statistics and a threshold ([reliability] smd)")


@dataclass(frozen=True)
class Decision:
    """Algorithm 1's output: the K candidates, their calibrated bounds (``None`` without a CQR
    model), the chosen chunk and index (``None`` for ``mean``), or why nothing was chosen."""

    candidates: Candidates
    bounds: np.ndarray | None
    chunk: np.ndarray | None
    index: int | None
    refusal: str | None
    cqr_s: float
    select_s: float


@dataclass(frozen=True)
class GateResult:
    """Algorithm 2's output: the state's Mahalanobis distance, the threshold, and the verdict."""

    distance: float
    threshold: float | None
    unsafe: bool
    smd_s: float


class _EndEpisode(Exception):
    """Ends an episode from inside a step, with the reason for ``end_reason``."""

    def __init__(self, reason: str, *, smd_halt: bool = False, protective: bool = False, fault: bool = False):
        super().__init__(reason)
        self.reason, self.smd_halt, self.protective, self.fault = reason, smd_halt, protective, fault


class Interrupted(BaseException):
    """A signal (SIGINT, SIGTERM) asks the process to stop; raised by the command's handler
    (``control.episode.SignalStop``), it ends the running episode through ``arm.close()`` with
    its record. A ``BaseException``, as ``KeyboardInterrupt`` is, so no ``except Exception``
    on the way swallows it."""

    def __init__(self, signum: int):
        super().__init__(f"interrupted by signal {signal.Signals(signum).name}")
        self.signum = signum


@dataclass
class _Episode:
    """What one episode carries from step to step: noise sources, the action queue, counters
    and the per-step signals that the result aggregates."""

    instruction: str
    generator: SeededNoise  # the candidates' noise: torch's CPU stream for the seed, without torch
    rng: np.random.Generator
    writer: EpisodeWriter | None
    watchdog: Watchdog
    queue: deque = field(default_factory=deque)
    steps: int = 0
    halts: int = 0
    holds: int = 0
    consecutive_holds: int = 0
    smd_halted: bool = False
    protective: bool = False
    success: bool | None = None
    end_reason: str = "max_steps"
    cqr_chosen: list = field(default_factory=list)
    cqr_min: list = field(default_factory=list)
    smd: list = field(default_factory=list)
    step_ms: list = field(default_factory=list)

    def result(self, mode: str, seed: int, meta: dict) -> EpisodeResult:
        def span(values):
            finite = [v for v in values if math.isfinite(v)]
            return [min(finite), max(finite)] if finite else [None, None]

        ms = self.step_ms
        return EpisodeResult(
            task=meta.get("task", ""), condition=meta.get("condition", ""), mode=mode, seed=seed,
            success=self.success, halted_by_smd=self.smd_halted, protective_stop=self.protective,
            steps=self.steps, end_reason=self.end_reason, halts=self.halts, holds=self.holds,
            scores={"cqr_chosen": aggregate(self.cqr_chosen), "cqr_min": aggregate(self.cqr_min),
                    "smd": aggregate(self.smd)},
            ranges={"cqr_chosen": span(self.cqr_chosen), "smd": span(self.smd)},
            decision_ms={"mean": float(np.mean(ms)) if ms else None,
                         "p50": float(np.percentile(ms, 50)) if ms else None,
                         "p99": float(np.percentile(ms, 99)) if ms else None},
            episode_dir=str(self.writer.folder) if self.writer is not None else None)


class ControlLoop:
    """One robot, its cameras, a policy and the :class:`Reliability` layer, run episode by
    episode with ``timing``. ``operator`` receives every record and decision and answers
    halts (a private channel when none is given).
    """

    def __init__(self, arm: Arm, cameras: dict, policy: Policy, reliability: Reliability, *,
                 timing: LoopTiming = LoopTiming(), operator: OperatorChannel | None = None):
        missing = sorted(set(timing.cameras) - set(cameras))
        if missing:
            raise ValueError(f"cameras {missing} are configured in [loop] cameras but not available "
                             f"(have {sorted(cameras)})")
        self.arm, self.cameras, self.policy = arm, {n: cameras[n] for n in timing.cameras}, policy
        self.reliability, self.timing = reliability, timing
        self.operator = operator or OperatorChannel()
        self.operator.stop_motion = arm.interrupt

    # ---------------------------------------------------------------- observation
    def observe(self, state: RobotState, instruction: str) -> tuple[Observation | None, dict, str | None]:
        """The latest frame of every camera and the 8-D state. Returns ``(obs, ages_s, why)``;
        ``obs`` is ``None`` with a reason when a frame is missing or older than allowed."""
        images, stamps, ages = {}, {}, {}
        for name, cam in self.cameras.items():
            frame = cam.latest()
            if frame is None:
                return None, ages, f"camera {name!r} has no frame yet"
            ages[name] = cam.now_s() - frame.stamp_s
            if ages[name] > self.timing.max_frame_age_s:
                return None, ages, (f"camera {name!r} frame is {ages[name]:.3f} s old "
                                    f"(limit {self.timing.max_frame_age_s} s)")
            images[name], stamps[name] = frame.image, frame.stamp_s
        s = state_from_tcp_pose(state.tcp_pose_base, state.grip)
        return Observation(images, s, instruction, state.timestamp_s, stamps), ages, None

    # ---------------------------------------------------------------- Algorithm 1
    def decide(self, obs: Observation, generator: Generator, rng: np.random.Generator) -> Decision:
        """Sample K candidate chunks in one call, bound each with CQR, select by mode."""
        rel = self.reliability
        cands = self.policy.sample(obs, rel.k, generator)
        t0 = time.perf_counter()
        bounds = None
        if rel.cqr is not None:
            # Score the action that will execute first (step 0 of each chunk) and its latent;
            # a NaN candidate gets a NaN bound and is never chosen.
            bounds = rel.cqr.score(features(cands.latents[:, 0], cands.actions[:, 0]), nonfinite="nan")
        t1 = time.perf_counter()
        try:
            chunk, index = select(cands.actions, bounds if rel.mode == "cqr" else None, rel.mode, rng)
            refusal = None
        except ValueError as err:
            chunk, index, refusal = None, None, str(err)
        return Decision(cands, bounds, chunk, index, refusal, t1 - t0, time.perf_counter() - t1)

    # ---------------------------------------------------------------- Algorithm 2
    def gate(self, state8: np.ndarray) -> GateResult:
        """Mahalanobis distance of the current state; unsafe above the calibrated threshold."""
        rel = self.reliability
        t0 = time.perf_counter()
        if rel.smd is None:
            return GateResult(float("nan"), None, False, 0.0)
        d = rel.smd.distance(state8)
        unsafe = rel.gate_enabled and d > rel.smd_threshold
        return GateResult(d, rel.smd_threshold, unsafe, time.perf_counter() - t0)

    # ---------------------------------------------------------------- the episode
    def _on_watchdog(self) -> None:
        try:
            self.arm.halt()
        except Exception as err:  # recorded by the loop when it sees the expiry
            self._watchdog_error = str(err)

    def run_episode(self, instruction: str, *, seed: int, max_steps: int, writer: EpisodeWriter | None = None,
                    done: Callable[[], bool] | None = None, meta: dict | None = None) -> EpisodeResult:
        """Run until ``done()`` is true, ``max_steps`` actions ran, an SMD halt is not resumed,
        or the robot/watchdog ends it. ``meta`` gives task, condition for the result."""
        meta = dict(meta or {})
        ep = _Episode(instruction, SeededNoise(seed), np.random.default_rng(seed), writer,
                      Watchdog(self.timing.decision_timeout_s, self._on_watchdog))
        self._watchdog_error = None
        self.operator.set_status(LoopStatus.RUNNING)
        try:
            try:  # before the arm starts: a policy that cannot reset ends the episode with 0 steps
                self.policy.reset()
            except (RuntimeError, ValueError) as err:
                raise _EndEpisode(f"policy_error: {type(err).__name__}: {err}", fault=True) from err
            self.arm.start()
            ep.watchdog.start()
            for step in range(max_steps):
                self._step(step, ep)
                if done is not None and done():
                    ep.success, ep.end_reason = True, "success"
                    break
        except _EndEpisode as end:
            ep.end_reason = end.reason
            ep.smd_halted |= end.smd_halt
            ep.protective |= end.protective
            if end.fault:
                self._record_fault(ep, end.reason)
        except RobotFault as fault:
            ep.end_reason = (f"watchdog: no decision for {ep.watchdog.expired_after_s:.2f} s" if ep.watchdog.expired
                             else f"robot_fault: {fault.reason}")
            ep.protective |= fault.protective_stop
            self._record_fault(ep, ep.end_reason)
        except UnsafeCommand as err:
            ep.end_reason = f"unsafe_command: {err}"
            self._record_fault(ep, ep.end_reason)
        except Interrupted as sig:
            ep.end_reason = str(sig)
        finally:
            ep.watchdog.stop()
            # The episode is over either way (a signal during close still lets it send stopScript):
            # keep the first reason.
            try:
                problem = self.arm.close()
            except (Exception, Interrupted) as err:
                problem = f"close failed: {err}"
            if problem:
                ep.end_reason += f"; {problem}"
            if self._watchdog_error:
                ep.end_reason += f"; watchdog halt failed: {self._watchdog_error}"
            self.operator.set_status(LoopStatus.DONE)
        try:
            ep.protective |= self.arm.status().protective_stopped
        except Exception:  # a backend that is gone cannot be asked; keep what we saw
            pass
        result = ep.result(self.reliability.mode, seed, meta)
        result.smd_gate, result.safety_mode = self.reliability.gate_enabled, self.arm.safety.config.mode
        return result

    def _step(self, step: int, ep: _Episode) -> None:
        """One executed action: (decide when the queue is empty), gate, act, record."""
        ep.watchdog.kick()
        t_step = time.perf_counter()
        state = self.arm.read()
        if state.protective_stopped:
            raise _EndEpisode("protective_stop", protective=True)
        if state.emergency_stopped:
            raise _EndEpisode("emergency_stop")
        r = StepRecord(step=step, robot_time_s=state.timestamp_s, mode=self.reliability.mode)
        if not ep.queue:
            self._observe_and_decide(r, state, ep, t_step)
        g = self.gate(state_from_tcp_pose(state.tcp_pose_base, state.grip))
        r.smd, r.smd_threshold = g.distance, g.threshold
        r.timings_ms["smd"] = g.smd_s * 1e3
        ep.smd.append(g.distance)
        if g.unsafe:
            self._halt_and_ask(r, g, state, ep, t_step)
            return
        request = self.operator.take_request()
        if request is not None:
            self._operator_stop(request, r, ep, t_step)
            return
        ticks = ticks_for_step(step, self.timing.decision_dt_s, self.arm.servo.rate_hz)
        if r.event is None and ep.queue:
            action = ep.queue.popleft()
            r.action = action.tolist()
            sent = self.arm.send_action(action, state, ticks)
            if sent.verdict is not None and sent.verdict.refused:
                r.event, r.detail = rec.EVENT_REFUSED, "; ".join(sent.verdict.reasons)
        else:
            sent = self.arm.hold(state, ticks)
        ep.holds += r.event is not None
        ep.consecutive_holds = ep.consecutive_holds + 1 if r.event is not None else 0
        self._record_sent(r, sent)
        after = self.arm.read()
        r.reported = after.to_json()
        ep.step_ms.append(self._emit(r, ep, t_step))
        if after.protective_stopped:
            raise _EndEpisode("protective_stop", protective=True)
        if ep.consecutive_holds >= self.timing.max_hold_steps:
            raise _EndEpisode(f"held {ep.consecutive_holds} steps in a row: {r.event} ({r.detail})")

    def _observe_and_decide(self, r: StepRecord, state: RobotState, ep: _Episode, t_step: float) -> None:
        """Frames + state → Algorithm 1 → the chunk's first actions queued (or a hold event)."""
        obs, ages, stale = self.observe(state, ep.instruction)
        r.frame_age_s = ages
        r.timings_ms["observe"] = (time.perf_counter() - t_step) * 1e3
        if obs is None:
            r.event, r.detail = rec.EVENT_STALE_FRAME, stale
            return
        try:
            d = self.decide(obs, ep.generator, ep.rng)
        except PolicyTimeout as err:  # no new motion this step; the next one asks again
            r.event, r.detail = rec.EVENT_POLICY_TIMEOUT, str(err)
            return
        except (RuntimeError, ValueError) as err:
            raise _EndEpisode(f"policy_error: {type(err).__name__}: {err}", fault=True) from err
        if ep.watchdog.expired:
            raise _EndEpisode(f"watchdog: no decision for {ep.watchdog.expired_after_s:.2f} s", fault=True)
        self._record_decision(r, d)
        self.operator.publish_decision(DecisionView(step=r.step, tcp_pose_base=state.tcp_pose_base,
                                                    actions=d.candidates.actions, bounds=d.bounds, index=d.index,
                                                    images=obs.images))
        if d.bounds is not None:
            finite = d.bounds[np.isfinite(d.bounds)]
            ep.cqr_min.append(float(finite.min()) if finite.size else float("nan"))
            ep.cqr_chosen.append(float(d.bounds[d.index]) if d.index is not None else float("nan"))
        if d.chunk is None:
            r.event, r.detail = rec.EVENT_NO_VALID_CANDIDATE, d.refusal
        else:
            ep.queue.extend(d.chunk[: self.timing.actions_per_decision])

    def _halt_and_ask(self, r: StepRecord, g: GateResult, state: RobotState, ep: _Episode, t_step: float) -> None:
        """Algorithm 2 said unsafe: stop motion, record why (and the zone the arm stopped in),
        wait for the operator."""
        self.arm.halt()
        here = self.arm.safety.assess(state.q, state.tcp_pose_base, state.tcp_pose_base)
        r.zone, r.zone_reasons = here.zone, list(here.reasons)
        ep.queue.clear()
        ep.halts += 1
        r.event = rec.EVENT_SMD_HALT
        r.detail = f"SMD {g.distance:.3f} > threshold {g.threshold:.3f}"
        r.reported = self.arm.read().to_json()
        self._emit(r, ep, t_step)
        ep.watchdog.pause()
        answer = self._wait_for_operator(r.detail)
        self._raise_if_interrupted()
        if answer != Answer.RESUME:
            raise _EndEpisode(f"halted_by_smd: {r.detail}; operator {answer}", smd_halt=True)
        self.arm.resume()

    def _operator_stop(self, request: Request, r: StepRecord, ep: _Episode, t_step: float) -> None:
        """A panel asked to halt, pause or abort: stop motion before this step commands any,
        record it; abort ends the episode, halt and pause wait for the operator's answer."""
        self._raise_if_interrupted()
        self.arm.halt()
        ep.queue.clear()
        r.event = {Request.HALT: rec.EVENT_OPERATOR_HALT, Request.PAUSE: rec.EVENT_OPERATOR_PAUSE,
                   Request.ABORT: rec.EVENT_OPERATOR_ABORT}[request]
        r.detail = f"operator {request}"
        r.reported = self.arm.read().to_json()
        self._emit(r, ep, t_step)
        if request == Request.ABORT:
            raise _EndEpisode("aborted by the operator")
        ep.watchdog.pause()
        answer = self.operator.wait_for_decision(r.detail, self.timing.halt_timeout_s, keepalive=self.arm.keepalive,
                                                 confirm_resume=request != Request.PAUSE)
        self._raise_if_interrupted()
        if answer != Answer.RESUME:
            raise _EndEpisode(f"operator {request}, then {answer}")
        self.arm.resume()

    # ---------------------------------------------------------------- helpers
    def _raise_if_interrupted(self) -> None:
        """A signal reaches a loop off the main thread through its channel (``OperatorChannel.interrupt``)."""
        if self.operator.interrupted is not None:
            raise Interrupted(self.operator.interrupted)

    def _wait_for_operator(self, reason: str) -> Answer | str:
        if self.timing.on_halt == "abort":
            return "abort (on_halt = abort)"
        return self.operator.wait_for_decision(reason, self.timing.halt_timeout_s, keepalive=self.arm.keepalive)

    @staticmethod
    def _record_decision(r: StepRecord, d: Decision) -> None:
        r.timings_ms.update({f"policy_{k}": v * 1e3 for k, v in d.candidates.timings_s.items()})
        r.timings_ms["cqr"], r.timings_ms["select"] = d.cqr_s * 1e3, d.select_s * 1e3
        r.cqr_bounds = None if d.bounds is None else d.bounds.tolist()
        r.chosen_index = d.index

    @staticmethod
    def _record_sent(r: StepRecord, sent: Sent) -> None:
        if sent.verdict is not None:
            r.zone, r.zone_reasons = sent.verdict.zone, list(sent.verdict.reasons)
        r.timings_ms["safety"] = sent.safety_s * 1e3
        r.timings_ms["servo"] = float(sent.tick_periods_s.sum() * 1e3)
        r.command = sent.to_json()

    def _emit(self, r: StepRecord, ep: _Episode, t_step: float) -> float:
        total_ms = (time.perf_counter() - t_step) * 1e3
        r.timings_ms["step"] = total_ms
        ep.steps += 1
        if ep.writer is not None:
            ep.writer.step(r)
        self.operator.publish(r)
        return total_ms

    def _record_fault(self, ep: _Episode, reason: str) -> None:
        r = StepRecord(step=ep.steps, robot_time_s=float("nan"), mode=self.reliability.mode, event=rec.EVENT_FAULT,
                       detail=reason)
        if ep.writer is not None:
            ep.writer.step(r)
        self.operator.publish(r)
