"""The control loop end to end on the real MuJoCo twin.

Policies are randomly initialised CompactFlowPolicy networks; faults are injected by thin
wrappers over the real policy, camera or backend (a NaN candidate, a frozen camera, a
``False`` from servoL, a stalled decision). The SMD statistics are fitted on nominal states
around the task workspace (the top-down gripper over the table), the CQR model on synthetic
features of the policy's width — both with the real reliability classes.
"""

import dataclasses
import threading
import time

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from reconvla_ur5.camera.twin import twin_cameras
from reconvla_ur5.control import records as rec
from reconvla_ur5.control.build import make_loop
from reconvla_ur5.control.config import load_config
from reconvla_ur5.control.operator import LoopStatus, Request
from reconvla_ur5.control.records import EpisodeWriter
from reconvla_ur5.conventions import state_from_tcp_pose
from reconvla_ur5.envs.task_env import TaskEnv
from reconvla_ur5.policy.compact import CompactFlowConfig, CompactFlowPolicy
from reconvla_ur5.policy.protocol import Candidates
from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD, smd_threshold_quantile
from reconvla_ur5.robot.safety import SafetyConfig, SafetyLayer

TASK = "wipes_near_red_cup"
MOTION_CALLS = ("servoL", "moveL", "moveJ", "speedL", "speedJ", "servoJ")


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    cfg = CompactFlowConfig(image_size=32, conv_channels=(8, 16), chunk_size=4, width=32, expert_layers=1,
                            heads=2, num_steps=3)
    return CompactFlowPolicy(cfg)


@pytest.fixture(scope="module")
def cqr(policy):
    rng = np.random.default_rng(0)
    width = policy.latent_dim + 7
    x = rng.normal(size=(1200, width)).astype(np.float32)
    d = np.abs(x[:, -7:-1]).sum(axis=1) * 0.01 + rng.exponential(0.01, size=1200)
    model = CQR(max_epochs=3, hidden=(16,), seed=0).fit(x[:800], d[:800])
    return model.calibrate(x[800:], d[800:])


@pytest.fixture(scope="module")
def home_rotation():
    env = TaskEnv(load_config())
    env.reset(TASK, "standard", seed=0, render=False)
    r = Rotation.from_rotvec(env.arm.read().tcp_pose_base[3:])
    env.close()
    return r


@pytest.fixture(scope="module")
def smd(home_rotation):
    """Nominal states: TCP over the table workspace (x 0.46 ± 0.06 m), gripper down with some
    yaw and a little tilt, any opening."""
    rng = np.random.default_rng(1)

    def states(n):
        pos = rng.normal([0.46, 0.0, 0.20], [0.06, 0.12, 0.08], size=(n, 3))
        yaw = Rotation.from_euler("z", rng.uniform(-0.6, 0.6, size=(n, 1)))
        tilt = Rotation.from_rotvec(rng.normal(0.0, 0.08, size=(n, 3)))
        rotvec = (tilt * yaw * home_rotation).as_rotvec()
        return np.stack([state_from_tcp_pose(np.concatenate([p, r]), g)
                         for p, r, g in zip(pos, rotvec, rng.uniform(0, 1, size=n))])

    model = SMD.fit(states(3000), ridge=1e-6)
    model.threshold = smd_threshold_quantile(model.score(states(1000)), 0.99)
    return model


def config(**sections):
    cfg = load_config()
    for section, changes in sections.items():
        cfg = cfg.replace(section, **changes)
    return cfg


class Episode:
    """A TaskEnv scene plus the loop built the way ``reconvla-ur5 run`` builds it."""

    def __init__(self, cfg, policy, cqr, smd, task=TASK, seed=0, wrap_backend=None, wrap_cameras=None):
        self.task = task
        self.env = TaskEnv(cfg)
        self.env.reset(task, "standard", seed, render=False)
        if wrap_backend is not None:
            self.env.arm.control = wrap_backend(self.env.arm.control)
        self.log = CallLog(self.env.arm)
        cams = twin_cameras(self.env.twin, cfg.loop.cameras)
        if wrap_cameras is not None:
            cams = wrap_cameras(cams)
        threshold = smd.threshold if smd is not None else None
        self.loop = make_loop(cfg, self.env.arm, cams, policy, cqr, smd, threshold)

    def run(self, tmp_path, max_steps, seed=0, done=None):
        writer = EpisodeWriter(tmp_path / "ep")
        result = self.loop.run_episode(self.env.instruction, seed=seed, max_steps=max_steps, writer=writer,
                                       done=done, meta={"task": self.task, "condition": "standard"})
        writer.finish(result)
        self.records = [line for line in (tmp_path / "ep" / "steps.jsonl").read_text().splitlines()]
        return result

    def steps(self):
        import json
        return [json.loads(line) for line in self.records]

    def close(self):
        self.env.close()


class CallLog:
    """Wraps the arm's control interface and records every call name in order."""

    def __init__(self, arm):
        self.calls = []
        inner = arm.control
        log = self.calls

        class Proxy:
            def __getattr__(self, name):
                attr = getattr(inner, name)
                if not callable(attr):
                    return attr

                def call(*args, **kwargs):
                    log.append(name)
                    return attr(*args, **kwargs)
                return call

        arm.control = Proxy()


class Drift:
    """Fault injection: the real policy's candidates, shrunk, plus a constant outward push —
    a policy that keeps carrying the arm towards a target beyond its reach."""

    def __init__(self, policy, push_m=(0.025, 0.0, 0.0), scale=0.002):
        self.policy, self.push, self.scale = policy, np.asarray(push_m), scale
        self.chunk_size, self.latent_dim = policy.chunk_size, policy.latent_dim

    def reset(self):
        self.policy.reset()

    def sample(self, obs, k, generator):
        c = self.policy.sample(obs, k, generator)
        a = c.actions.copy()
        a[..., :6] *= self.scale
        a[..., :3] += self.push
        a[..., 6] = 0.0
        return Candidates(a, c.latents, c.timings_s)


class NaNCandidates:
    """Fault injection: the listed candidates' chunks become NaN."""

    def __init__(self, policy, bad):
        self.inner, self.bad = Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), list(bad)
        self.chunk_size, self.latent_dim = policy.chunk_size, policy.latent_dim

    def reset(self):
        pass

    def sample(self, obs, k, generator):
        c = self.inner.sample(obs, k, generator)
        a = c.actions.copy()
        a[self.bad] = np.nan
        return Candidates(a, c.latents, c.timings_s)


class Slow:
    """Fault injection: a decision that takes ``delay_s`` of wall time (a stalled GPU)."""

    def __init__(self, policy, delay_s, after=1):
        self.inner, self.delay_s, self.after, self.n = Drift(policy, (0, 0, 0), 0.01), delay_s, after, 0
        self.chunk_size, self.latent_dim = policy.chunk_size, policy.latent_dim

    def reset(self):
        self.n = 0

    def sample(self, obs, k, generator):
        self.n += 1
        if self.n > self.after:
            time.sleep(self.delay_s)
        return self.inner.sample(obs, k, generator)


def tcp_path(ep):
    return np.array([s["reported"]["tcp_pose_base"][:3] for s in ep.steps() if s.get("reported")])


# ------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("mode", ["default", "random", "mean", "cqr"])
def test_short_episode_in_each_mode(tmp_path, policy, cqr, smd, mode):
    cfg = config(reliability={"mode": mode, "k": 3})
    ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), cqr, smd)
    try:
        result = ep.run(tmp_path, max_steps=4)
    finally:
        ep.close()
    assert result.steps == 4 and result.end_reason.startswith("max_steps") and not result.protective_stop
    steps = ep.steps()
    assert [s["step"] for s in steps] == [0, 1, 2, 3]
    for s in steps:
        assert len(s["cqr_bounds"]) == 3 and all(b is not None for b in s["cqr_bounds"])
        assert s["smd"] is not None and s["smd"] < smd.threshold and s["zone"] == "safe"
        assert s["command"]["ticks"] in (12, 13) and s["reported"]["timestamp_s"] > s["robot_time_s"]
        assert {"policy_total", "cqr", "select", "smd", "safety", "servo"} <= set(s["timings_ms"])
        if mode == "cqr":
            assert s["chosen_index"] == int(np.argmin(s["cqr_bounds"]))
        elif mode == "default":
            assert s["chosen_index"] == 0
        elif mode == "mean":
            assert s["chosen_index"] is None
    # 4 steps of 0.1 s at 125 Hz: 50 servo periods = 0.4 s of controller time
    assert steps[-1]["reported"]["timestamp_s"] == pytest.approx(0.4, abs=1e-6)
    assert result.scores["smd"]["max"] == pytest.approx(max(s["smd"] for s in steps))
    assert ep.log.calls[-2:] == ["servoStop", "stopScript"]


def test_the_gate_without_statistics_and_at_its_threshold(tmp_path, policy, cqr, smd):
    import math

    # Without SMD statistics (and so without the gate) the distance is NaN, never unsafe.
    ep = Episode(config(reliability={"mode": "cqr", "k": 2, "smd_gate": False}), policy, cqr, None)
    try:
        state = ep.loop.arm.read()
        s8 = state_from_tcp_pose(state.tcp_pose_base, state.grip)
        g = ep.loop.gate(s8)
        assert math.isnan(g.distance) and g.threshold is None and g.unsafe is False and g.smd_s == 0.0
        # With statistics: unsafe strictly above the threshold, not at it.
        d = smd.distance(s8)
        for threshold, unsafe in ((d, False), (float(np.nextafter(d, -np.inf)), True)):
            ep.loop.reliability = dataclasses.replace(ep.loop.reliability, smd=smd, smd_threshold=threshold,
                                                      gate_enabled=True)
            g = ep.loop.gate(s8)
            assert (g.distance, g.threshold, g.unsafe) == (d, threshold, unsafe)
            assert 0 < g.smd_s < 60  # the duration of this call, not a clock reading
    finally:
        ep.close()


def test_workspace_edge_smd_halts_before_the_protective_stop_and_without_it_the_arm_stops_hard(
        tmp_path, policy, cqr, smd):
    # observe mode: the safety layer records zones but lets the arm run to its limits,
    # as in the paper's workspace-edge comparison.
    gated = Episode(config(reliability={"mode": "cqr", "k": 3}, safety={"mode": "observe"}),
                    Drift(policy), cqr, smd, task="wipes_near_red_cup_edge")
    try:
        with_gate = gated.run(tmp_path / "gate", max_steps=60)
        after_halt = list(gated.log.calls)
    finally:
        gated.close()
    assert with_gate.halted_by_smd and not with_gate.protective_stop and with_gate.halts == 1
    steps = gated.steps()
    assert steps[-1]["event"] == rec.EVENT_SMD_HALT and steps[-1]["smd"] > smd.threshold
    assert steps[-1]["reported"]["safety_mode"] == 1  # normal: the controller is still active
    assert steps[-1]["zone"] in ("safe", "warning")  # stopped before the failure region
    halt_at = len(after_halt) - 1 - after_halt[::-1].index("servoL")
    assert not set(after_halt[halt_at + 1:]) & set(MOTION_CALLS)

    ungated = Episode(config(reliability={"mode": "cqr", "k": 3, "smd_gate": False}, safety={"mode": "observe"}),
                      Drift(policy), cqr, smd, task="wipes_near_red_cup_edge")
    try:
        without_gate = ungated.run(tmp_path / "nogate", max_steps=60)
    finally:
        ungated.close()
    assert without_gate.protective_stop and not without_gate.halted_by_smd
    assert without_gate.steps > with_gate.steps
    # the SMD crossed the threshold on the ungated run too, before its protective stop
    smd_trace = [s["smd"] for s in ungated.steps() if s.get("smd") is not None]
    assert max(smd_trace) > smd.threshold
    # and the halt came earlier along the same outward path
    assert tcp_path(gated)[-1][0] < tcp_path(ungated)[-1][0]


def test_no_motion_command_after_a_halt_while_the_operator_is_asked(tmp_path, policy, cqr, smd):
    cfg = config(reliability={"mode": "cqr", "k": 3}, safety={"mode": "observe"},
                 loop={"on_halt": "wait", "halt_timeout_s": 0.5}, servo={"controller_watchdog_hz": 2.0})
    ep = Episode(cfg, Drift(policy, push_m=(0.04, 0.0, 0.0)), cqr, smd, task="wipes_near_red_cup_edge")
    try:
        result = ep.run(tmp_path, max_steps=60)
    finally:
        ep.close()
    assert result.halted_by_smd and result.end_reason.endswith("operator timeout")
    halt = ep.steps()[-1]
    # the record and the operator's prompt both say which distance crossed which threshold
    why = f"SMD {halt['smd']:.3f} > threshold {halt['smd_threshold']:.3f}"
    assert halt["event"] == rec.EVENT_SMD_HALT and halt["detail"] == why and halt["smd"] > halt["smd_threshold"]
    assert ep.loop.operator.halt_reason == why and result.end_reason == f"halted_by_smd: {why}; operator timeout"
    calls = ep.log.calls
    stop = calls.index("servoStop")
    assert "servoL" in calls[:stop] and not set(calls[stop:]) & set(MOTION_CALLS)
    assert calls[stop:].count("kickWatchdog") >= 3  # the controller's watchdog fed while the operator is asked
    assert calls[-1] == "stopScript"


def test_operator_resume_lets_the_loop_continue(tmp_path, policy, cqr, smd):

    cfg = config(reliability={"mode": "cqr", "k": 3}, safety={"mode": "observe"},
                 loop={"on_halt": "wait", "halt_timeout_s": 5.0})
    ep = Episode(cfg, Drift(policy, push_m=(0.04, 0.0, 0.0)), cqr, smd, task="wipes_near_red_cup_edge")
    answers = iter([ep.loop.operator.resume, ep.loop.operator.abort])

    def answer_when_halted(record):
        if record.event == rec.EVENT_SMD_HALT:
            threading.Timer(0.05, next(answers)).start()

    ep.loop.operator.subscribe(answer_when_halted)
    try:
        result = ep.run(tmp_path, max_steps=60)
    finally:
        ep.close()
    # resumed once (the state is still out of distribution, so it halts again), then aborted
    assert result.halts == 2 and result.halted_by_smd and result.end_reason.endswith("operator abort")


@pytest.mark.parametrize("when", ["running", "halted"])
def test_a_signal_through_the_channel_ends_the_episode_as_interrupted(tmp_path, policy, cqr, smd, when):
    """``run --panel`` runs the loop off the main thread: a signal reaches it through
    ``OperatorChannel.interrupt``, running or waiting on an SMD halt, as it would in the main thread."""
    import signal

    cfg = config(reliability={"mode": "cqr", "k": 3}, safety={"mode": "observe"},
                 loop={"on_halt": "wait", "halt_timeout_s": 20.0})
    if when == "halted":  # drifts out of the nominal states: an SMD halt, then a wait
        ep = Episode(cfg, Drift(policy, push_m=(0.04, 0.0, 0.0)), cqr, smd, task="wipes_near_red_cup_edge")
    else:
        ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), cqr, smd)
    ch = ep.loop.operator

    def signal_when(record):
        if (when == "halted" and record.event == rec.EVENT_SMD_HALT) or (when == "running" and record.step == 2):
            threading.Timer(0.1, ch.interrupt, args=(signal.SIGTERM,)).start()

    ch.subscribe(signal_when)
    try:
        result = ep.run(tmp_path, max_steps=60)
    finally:
        ep.close()
    assert result.end_reason == "interrupted by signal SIGTERM" and ch.run_aborted
    assert result.halts == (1 if when == "halted" else 0)
    assert ep.log.calls[-2:] == ["servoStop", "stopScript"]
    stop = ep.log.calls.index("servoStop")
    assert not set(ep.log.calls[stop:]) & set(MOTION_CALLS)


class OperatorAt:
    """Presses a panel button at given steps and answers each stop from another thread, the
    way the panel does; notes the control calls made while the loop waited."""

    def __init__(self, ep, request, at_steps, answers, hold_s):
        self.ep, self.request, self.at_steps, self.answers, self.hold_s = ep, request, set(at_steps), list(answers), hold_s
        self.seen = []  # (halt_reason, resume_needs_confirmation, calls made while halted)
        ep.loop.operator.subscribe(self)

    def __call__(self, record):
        ch = self.ep.loop.operator
        if record.step in self.at_steps and record.event is None:
            ch.request(self.request)
        elif record.event is not None and record.event.endswith(":operator") and self.answers:
            threading.Thread(target=self._answer, args=(self.answers.pop(0), len(self.ep.log.calls)),
                             daemon=True).start()

    def _answer(self, answer, calls_before):
        ch = self.ep.loop.operator
        while ch.status != LoopStatus.HALTED:
            time.sleep(0.01)
        time.sleep(self.hold_s)  # longer than the decision watchdog: a wait is not a stall
        self.seen.append((ch.halt_reason, ch.resume_needs_confirmation, self.ep.log.calls[calls_before:]))
        answer()


@pytest.mark.parametrize("request_", [Request.HALT, Request.PAUSE])
def test_an_operator_halt_or_pause_stops_motion_until_resumed(tmp_path, policy, cqr, smd, request_):
    cfg = config(reliability={"mode": "cqr", "k": 2}, loop={"decision_timeout_s": 1.0, "halt_timeout_s": 20.0},
                 servo={"controller_watchdog_hz": 2.0})
    ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), cqr, smd)
    op = OperatorAt(ep, request_, at_steps=(1, 4), answers=[ep.loop.operator.resume, ep.loop.operator.abort],
                    hold_s=1.3)
    try:
        result = ep.run(tmp_path, max_steps=12)
    finally:
        ep.close()
    event = {Request.HALT: rec.EVENT_OPERATOR_HALT, Request.PAUSE: rec.EVENT_OPERATOR_PAUSE}[request_]
    steps = ep.steps()
    stops = [s for s in steps if s["event"] == event]
    # asked after steps 1 and 4: stopped at steps 2 and 5, resumed once in between, then aborted
    assert [s["step"] for s in stops] == [2, 5] and all(s["detail"] == f"operator {request_}" for s in stops)
    assert all(s["reported"] is not None and s["action"] is None for s in stops)
    assert result.end_reason == f"operator {request_}, then abort" and result.steps == 6
    assert not result.halted_by_smd and result.halts == 0
    assert [s["step"] for s in steps] == list(range(6)) and steps[3]["event"] is None
    # a pause is the operator's own: its resume needs no confirmation; a halt's does
    assert [(reason, confirm) for reason, confirm, _ in op.seen] == [(f"operator {request_}", request_ == Request.HALT)] * 2
    for _, _, calls in op.seen:
        # no motion while waiting, and the controller's watchdog (2 Hz) kept fed every 0.1 s
        assert not set(calls) & set(MOTION_CALLS) and calls.count("kickWatchdog") >= 8, calls
    assert "servoL" in ep.log.calls[ep.log.calls.index("servoStop"):]  # motion came back after the resume
    assert ep.log.calls[-2:] == ["servoStop", "stopScript"]


def test_an_unanswered_operator_halt_ends_at_the_halt_timeout(tmp_path, policy, cqr, smd):
    cfg = config(reliability={"mode": "cqr", "k": 2}, loop={"halt_timeout_s": 0.4})
    ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), cqr, smd)
    OperatorAt(ep, Request.HALT, at_steps=(1,), answers=[], hold_s=0.0)
    t0 = time.monotonic()
    try:
        result = ep.run(tmp_path, max_steps=12)
    finally:
        ep.close()
    assert result.end_reason == "operator halt, then timeout" and result.steps == 3
    assert time.monotonic() - t0 < 60.0  # it did not wait for ever


def test_an_operator_abort_ends_the_episode_at_the_next_step(tmp_path, policy, cqr, smd):
    cfg = config(reliability={"mode": "cqr", "k": 2})
    ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), cqr, smd)
    OperatorAt(ep, Request.ABORT, at_steps=(2,), answers=[], hold_s=0.0)
    try:
        result = ep.run(tmp_path, max_steps=12)
    finally:
        ep.close()
    steps = ep.steps()
    assert result.end_reason == "aborted by the operator" and result.steps == 4
    assert steps[-1]["step"] == 3 and steps[-1]["event"] == rec.EVENT_OPERATOR_ABORT
    assert steps[-1]["detail"] == "operator abort" and steps[-1]["reported"] is not None
    stop = ep.log.calls.index("servoStop")
    assert not set(ep.log.calls[stop:]) & set(MOTION_CALLS)


def test_nan_candidates_are_never_chosen_and_an_all_nan_decision_holds(tmp_path, policy, cqr, smd):
    ep = Episode(config(reliability={"mode": "cqr", "k": 4}), NaNCandidates(policy, bad=[0, 2]), cqr, smd)
    try:
        ep.run(tmp_path / "some", max_steps=3)
    finally:
        ep.close()
    for s in ep.steps():
        assert s["chosen_index"] in (1, 3) and s["cqr_bounds"][0] is None and s["event"] is None

    ep = Episode(config(reliability={"mode": "default", "k": 4}), NaNCandidates(policy, bad=[0]), cqr, smd)
    start = ep.env.arm.read().tcp_pose_base
    try:
        result = ep.run(tmp_path / "first", max_steps=3)
    finally:
        ep.close()
    steps = ep.steps()
    assert all(s["event"] == rec.EVENT_NO_VALID_CANDIDATE for s in steps) and result.holds == 3
    assert np.abs(tcp_path(ep) - start[:3]).max() < 1e-3  # held in place
    for s in steps:
        assert s["command"]["target_pose"] == pytest.approx(start.tolist(), abs=1e-9)


def test_a_stale_frame_holds_the_arm(tmp_path, policy, cqr, smd):
    class Frozen:
        """Fault injection: the camera delivers its first frame forever."""

        def __init__(self, cam):
            self.cam, self.name, self.frame = cam, cam.name, None

        def start(self):
            pass

        def stop(self):
            pass

        def now_s(self):
            return self.cam.now_s()

        def latest(self):
            self.frame = self.frame or self.cam.latest()
            return self.frame

    cfg = config(reliability={"mode": "random", "k": 2}, loop={"max_frame_age_s": 0.15, "max_hold_steps": 3})
    ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.01, 0.0), scale=0.0), cqr, smd,
                 wrap_cameras=lambda cams: {**cams, "wrist": Frozen(cams["wrist"])})
    try:
        result = ep.run(tmp_path, max_steps=8)
    finally:
        ep.close()
    events = [s["event"] for s in ep.steps()]
    # three holds in a row end the episode (max_hold_steps = 3)
    assert result.steps == 5 and result.end_reason.startswith("held 3 steps in a row: hold:stale_frame")
    # frames are 0, 0.1 (decisions 0, 1) then 0.2 s old and more: stale from step 2 on
    assert events == [None, None, rec.EVENT_STALE_FRAME, rec.EVENT_STALE_FRAME, rec.EVENT_STALE_FRAME]
    assert result.holds == 3
    y = tcp_path(ep)[:, 1]
    assert y[1] - y[0] > 0.005 and abs(y[4] - y[2]) < 0.003  # moved, then held
    assert "wrist" in ep.steps()[2]["detail"]


def test_a_backend_false_ends_the_episode_safely_with_the_reason(tmp_path, policy, cqr, smd):
    class FailingServo:
        """Fault injection: the real control interface, whose 30th servoL returns False."""

        def __init__(self, inner):
            self.inner, self.n = inner, 0

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def servoL(self, *args):
            self.n += 1
            return False if self.n == 30 else self.inner.servoL(*args)

    ep = Episode(config(reliability={"mode": "cqr", "k": 3}), Drift(policy, (0, 0, 0), 0.01), cqr, smd,
                 wrap_backend=FailingServo)
    try:
        result = ep.run(tmp_path, max_steps=10)
        program_running = ep.env.twin.control.isProgramRunning()
    finally:
        ep.close()
    assert result.end_reason.startswith("robot_fault: servoL() returned False")
    assert result.steps == 2 and not result.protective_stop
    last = ep.steps()[-1]
    assert last["event"] == rec.EVENT_FAULT and "servoL() returned False" in last["detail"]
    assert ep.log.calls[-2:] == ["servoStop", "stopScript"] and not program_running


def test_an_unreachable_target_is_refused_in_enforce_mode(tmp_path, policy, cqr, smd):
    # Clamps wide open, so only reachability decides: each action asks for 0.4 m outward. A loop
    # configuration refuses such a step (beyond the tool's 1 m/s per decision), so the arm's layer
    # is given it directly.
    wide = SafetyConfig(mode="enforce", max_step_m=2.0, workspace_min_m=(-2.0, -2.0, -0.5),
                        workspace_max_m=(2.0, 2.0, 2.0))
    cfg = config(reliability={"mode": "cqr", "k": 3, "smd_gate": False})
    ep = Episode(cfg, Drift(policy, push_m=(0.6, 0.0, 0.0)), cqr, smd)
    ep.env.arm.safety = SafetyLayer(wide, ep.env.arm.safety.kinematics)
    start = ep.env.arm.read().tcp_pose_base
    try:
        result = ep.run(tmp_path, max_steps=3)
    finally:
        ep.close()
    assert not result.protective_stop and result.holds == 3
    for s in ep.steps():
        assert s["event"] == rec.EVENT_REFUSED and s["zone"] == "failure"
        assert any("unreachable" in r for r in s["zone_reasons"])
    assert np.abs(tcp_path(ep) - start[:3]).max() < 1e-3

    observe = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, mode="observe"))
    ep = Episode(observe, Drift(policy, push_m=(0.6, 0.0, 0.0)), cqr, smd)
    try:
        result = ep.run(tmp_path / "observe", max_steps=3)
    finally:
        ep.close()
    assert result.protective_stop  # the twin's own stop: what enforce mode prevented


def test_the_watchdog_stops_the_arm_when_a_decision_stalls(tmp_path, policy, cqr, smd):
    cfg = config(reliability={"mode": "random", "k": 2}, loop={"decision_timeout_s": 2.5})
    ep = Episode(cfg, Slow(policy, delay_s=4.0, after=2), cqr, smd)
    try:
        result = ep.run(tmp_path, max_steps=10)
    finally:
        ep.close()
    assert result.end_reason.startswith("watchdog: no decision for") and result.steps == 2
    calls = ep.log.calls
    first_stop = calls.index("servoStop")
    assert "servoL" not in calls[first_stop:]


def test_a_failed_watchdog_halt_is_recorded(tmp_path, policy, cqr, smd):
    cfg = config(reliability={"mode": "random", "k": 2}, loop={"decision_timeout_s": 1.0})
    ep = Episode(cfg, Slow(policy, delay_s=2.0, after=2), cqr, smd)
    halt = ep.loop.arm.halt

    def halt_fails_off_the_loop_thread():
        if threading.current_thread().name == "loop-watchdog":
            raise RuntimeError("servoStop() refused")
        halt()

    ep.loop.arm.halt = halt_fails_off_the_loop_thread
    try:
        result = ep.run(tmp_path, max_steps=10)
    finally:
        ep.close()
    assert result.end_reason.startswith("watchdog: no decision for")
    assert result.end_reason.endswith("; watchdog halt failed: servoStop() refused")


def test_several_actions_of_a_chunk_per_decision(tmp_path, policy, cqr, smd):
    cfg = config(reliability={"mode": "cqr", "k": 3}, loop={"actions_per_decision": 3})
    ep = Episode(cfg, Drift(policy, push_m=(0.0, 0.0, 0.0), scale=0.01), cqr, smd)
    try:
        result = ep.run(tmp_path, max_steps=7)
    finally:
        ep.close()
    steps = ep.steps()
    assert result.steps == 7
    decided = [s["step"] for s in steps if s["cqr_bounds"] is not None]
    assert decided == [0, 3, 6]
    assert all(s["action"] is not None and s["event"] is None for s in steps)
    # the queued actions are the chunk's next ones, not the first one repeated
    assert steps[1]["action"] != steps[0]["action"] and steps[2]["action"] != steps[1]["action"]


def test_a_failing_policy_ends_the_episode_safely(tmp_path, policy, cqr, smd):
    class Broken(Slow):
        """Fault injection: the third decision raises (say, a CUDA error)."""

        def sample(self, obs, k, generator):
            self.n += 1
            if self.n == 3:
                raise RuntimeError("CUDA error: an illegal memory access was encountered")
            return self.inner.sample(obs, k, generator)

    ep = Episode(config(reliability={"mode": "cqr", "k": 2}), Broken(policy, 0.0), cqr, smd)
    try:
        result = ep.run(tmp_path, max_steps=6)
    finally:
        ep.close()
    assert result.steps == 2 and result.end_reason.startswith("policy_error: RuntimeError: CUDA error")
    assert ep.steps()[-1]["event"] == rec.EVENT_FAULT
    assert ep.log.calls[-2:] == ["servoStop", "stopScript"]


def test_an_emergency_stop_ends_the_episode(tmp_path, policy, cqr, smd):
    ep = Episode(config(reliability={"mode": "cqr", "k": 2}), Drift(policy, (0, 0, 0), 0.01), cqr, smd)

    def press_after_step_one(record):
        if record.step == 1:
            ep.env.twin.press_emergency_stop()

    ep.loop.operator.subscribe(press_after_step_one)
    try:
        result = ep.run(tmp_path, max_steps=6)
    finally:
        ep.close()
    assert result.steps == 2 and result.end_reason.startswith("emergency_stop")
    assert not result.protective_stop


def test_workspace_edge_with_the_shipped_sim_smd(tmp_path, policy, cqr):
    """The committed sim-cell SMD (calibration/sim/smd: expert states, 0.99 quantile) halts
    the outward drift before the twin's protective stop; without the gate the stop comes."""
    shipped = load_config().reliability.smd
    smd = SMD.load(shipped)
    outcomes = {}
    for gate in (True, False):
        cfg = config(reliability={"mode": "cqr", "k": 3, "smd_gate": gate}, safety={"mode": "observe"})
        ep = Episode(cfg, Drift(policy), cqr, smd, task="wipes_near_red_cup_edge")
        try:
            outcomes[gate] = (ep.run(tmp_path / str(gate), max_steps=60), tcp_path(ep)[-1])
        finally:
            ep.close()
    (gated, x_halt), (ungated, x_stop) = outcomes[True], outcomes[False]
    assert gated.halted_by_smd and not gated.protective_stop
    assert ungated.protective_stop and not ungated.halted_by_smd
    assert x_halt[0] < x_stop[0] and ungated.scores["smd"]["max"] > smd.threshold


def test_episode_observers_see_only_their_own_episode(tmp_path, policy, cqr, smd):
    """``run_twin_episode``'s step and decision observers follow that episode and are gone after
    it: a channel shared by a whole run (the panel's) keeps no callback of an earlier trial."""
    from reconvla_ur5.control.episode import run_twin_episode
    from reconvla_ur5.control.operator import OperatorChannel
    from reconvla_ur5.envs.tasks import load_task

    cfg = config(reliability={"mode": "cqr", "k": 3})
    channel, steps, decisions = OperatorChannel(), [], []
    env = TaskEnv(cfg)
    try:
        run_twin_episode(cfg, env, (policy, cqr, smd, smd.threshold), load_task(TASK), "standard", 0, tmp_path / "a",
                         max_steps=3, operator=channel, observers=(steps.append,),
                         decision_observers=(decisions.append,))
        assert len(steps) == 3 and [d.step for d in decisions] == [0, 1, 2]
        run_twin_episode(cfg, env, (policy, cqr, smd, smd.threshold), load_task(TASK), "standard", 1, tmp_path / "b",
                         max_steps=2, operator=channel)
    finally:
        env.close()
    assert len(steps) == 3 and len(decisions) == 3
