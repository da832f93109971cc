"""The fast controller (the default) against its reference mode (``precise=True``: the per-step
code the twin had before issue #18, bit for bit): the same demonstrations, the same protective
stops, the same contact log, and each shortcut against the computation it replaces.

Tolerances. Fast mode changes the physics' input in two ways only: a Cartesian target's IK
solution (the same damped least squares and convergence tolerance, 1 µm / 10 µrad for servoL,
from an extrapolated seed, so the two solutions differ by up to that tolerance) and the servo
filter's closed form (rounding, 1e-15 rad). Everything else — the reference checks, the contact
forces, the gripper loop — decides the same or feeds nothing back. Over twelve seeded expert
episodes (4 tasks × seeds 3, 5, 11) the largest differences from the reference were 2.3e-6 m in
the TCP, 6.2e-6 m and 3.5e-5 (quaternion components) in an object's pose and 7.4e-6 in an
action; the tolerances below are ~20-40× that, still a tenth of the 1 mm the servo tests accept.
"""

import copy

import numpy as np
import pytest

from reconvla_ur5.robot import interface as ur
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin import twin as twin_module
from reconvla_ur5.twin.controller import (MjKinematics, ProtectiveStopLimits, Servo, mat_to_rotvec,
                                         rotation_error, rotvec_to_quat)
from reconvla_ur5.twin.twin import Twin

TCP_TOL_M = 1e-4          # TCP position, per decision
OBJECT_POS_TOL_M = 1e-4   # every object's position, per decision
OBJECT_QUAT_TOL = 1e-3    # every object's quaternion components (sign-aligned), per decision
ACTION_TOL = 1e-4         # the recorded 7-D actions
PERIOD_S = 0.008          # one 125 Hz servo period


def _offset(pose, dx=0.0, dy=0.0, dz=0.0):
    return [pose[0] + dx, pose[1] + dy, pose[2] + dz, *pose[3:]]


# --- whole episodes ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def env():
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.envs.task_env import TaskEnv

    e = TaskEnv(load_config())
    yield e
    e.close()


class _PreciseTwin(Twin):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, precise=True, **kwargs)


def _expert_episode(env, task_name, seed):
    """A seeded scripted-expert episode; per decision the TCP pose and every object's pose."""
    from reconvla_ur5.envs import tasks as T
    from reconvla_ur5.envs.demos import run_expert_episode
    from reconvla_ur5.envs.task_env import TaskEnv

    trace = []
    real_step = TaskEnv.step

    def step(self, *args, **kwargs):
        obs = real_step(self, *args, **kwargs)
        trace.append((np.array(obs.robot.tcp_pose_base), {n: self.twin.object_pose(n) for n in self.twin.object_names}))
        return obs

    TaskEnv.step = step
    try:
        ep = run_expert_episode(env, T.load_task(task_name), "standard", seed, render=False)
    finally:
        TaskEnv.step = real_step
    ep["trace"] = trace
    ep["contacts"] = env.twin.robot_contacts()
    ep["actions"] = np.array([f["action"] for f in ep["frames"]])
    return ep


@pytest.mark.parametrize("task_name, seed", [("red_container_near_blue_bin", 11), ("wipes_near_red_cup", 11)])
def test_a_seeded_expert_episode_is_the_precise_one_within_tolerance(env, monkeypatch, task_name, seed):
    fast = _expert_episode(env, task_name, seed)
    monkeypatch.setattr(twin_module, "Twin", _PreciseTwin)
    precise = _expert_episode(env, task_name, seed)
    assert env.twin.controller.precise
    assert fast["success"] and precise["success"], (fast["reason"], precise["reason"])
    assert fast["steps"] == precise["steps"] and not fast["protective_stop"]
    np.testing.assert_allclose(fast["actions"], precise["actions"], rtol=0, atol=ACTION_TOL)
    for (tcp_f, objs_f), (tcp_p, objs_p) in zip(fast["trace"], precise["trace"]):
        assert np.abs(tcp_f[:3] - tcp_p[:3]).max() < TCP_TOL_M
        assert np.linalg.norm(rotation_error(*(_rot(tcp_f), _rot(tcp_p)))) < 1e-3
        for name, (pos, quat) in objs_f.items():
            pos_p, quat_p = objs_p[name]
            assert np.abs(pos - pos_p).max() < OBJECT_POS_TOL_M, name
            assert np.abs(quat * np.sign(quat @ quat_p) - quat_p).max() < OBJECT_QUAT_TOL, name
    # The contact log as informative as before: the same bodies, first touched at the same
    # physics step, the same part, the peak force equal within the trajectories' difference.
    assert set(fast["contacts"]) == set(precise["contacts"])
    for name, c in fast["contacts"].items():
        p = precise["contacts"][name]
        assert abs(c.first_time_s - p.first_time_s) < 0.5 * C.PHYSICS_DT_S and c.part == p.part
        assert c.peak_force_n == pytest.approx(p.peak_force_n, rel=1e-2)


def _rot(pose):
    from reconvla_ur5.twin.controller import rotvec_to_mat

    return rotvec_to_mat(pose[3:])


# --- protective stops ----------------------------------------------------------------------

def _stop_time(model, script, limits=None, precise=False):
    """Run ``script(twin)``; the sim time and cause of the first protective stop (None if none)."""
    twin = Twin(model, limits=limits, precise=precise, control_rate_hz=125.0)
    ctl, stops = twin.controller, []
    real = ctl.protective_stop

    def record(reason):
        stops.append((float(twin.data.time), reason.split(" ")[0]))
        real(reason)

    ctl.protective_stop = record
    script(twin)
    twin.close()
    return stops[0] if stops else None


def _moveL_into_table(twin):
    start = twin.receive.getActualTCPPose()
    twin.control.moveL([start[0], 0.2, -0.04, *start[3:]], 0.1, 0.5)


def _servoL_stream(direction_m):
    def run(twin):
        c, r = twin.control, twin.receive
        if direction_m[2] < 0:
            c.moveL(_offset(r.getActualTCPPose(), dy=0.2))   # beside the cube
        start = r.getActualTCPPose()
        for k in range(1, 500):   # at 0.1 m/s, down to 5 cm into the table or up to 0.7 m
            t0 = c.initPeriod()
            dx, dy, dz = (d * PERIOD_S * k for d in direction_m)
            target = _offset(start, dx, dy, min(max(dz, -0.05 - start[2]), 0.7 - start[2]))
            if not c.servoL(target, 0, 0, PERIOD_S, 0.1, 300):
                break
            c.waitPeriod(t0)
    return run


def _servoJ_pan(twin):
    c = twin.control
    q0 = np.array(twin.receive.getActualQ())
    for k in range(1, 200):
        t0 = c.initPeriod()
        if not c.servoJ(list(q0 + [0.5 * PERIOD_S * k, 0, 0, 0, 0, 0]), 0, 0, PERIOD_S, 0.1, 300):
            break
        c.waitPeriod(t0)


def _moveJ_pan(twin):
    q = list(C.HOME_Q_RAD)
    q[0] = 3.4
    twin.control.moveJ(q, 0.5, 1.0)


def _fold_gripper(twin):
    q = list(C.HOME_Q_RAD)
    q[3] += 2.5
    twin.control.moveJ(q, 0.5, 1.0)


_TIGHT_JOINTS = ProtectiveStopLimits(joint_lower_rad=(2.5, -3, -3, -3, -3, -3), joint_upper_rad=(3.2, 3, 3, 3, 3, 3))
_LOW_ROOF = ProtectiveStopLimits(box_max_m=(0.95, 0.65, 0.35))


@pytest.mark.parametrize("script, limits, cause, same_step", [
    (_moveL_into_table, None, "contact", False),
    (_servoL_stream((0.0, 0.0, -0.1)), None, "contact", False),        # down into the table
    (_servoL_stream((0.0, 0.0, 0.1)), _LOW_ROOF, "TCP", False),        # up out of the safety box
    (_servoL_stream((0.0, 0.0, 0.1)), ProtectiveStopLimits(planes=(((0.0, 0.0, -1.0), -0.35),)), "TCP", False),
    (_servoJ_pan, _TIGHT_JOINTS, "joint", True),                        # the joint limit, joint space
    (_moveJ_pan, _TIGHT_JOINTS, "joint", True),
    (_fold_gripper, None, "contact", True),                             # self-collision
], ids=["moveL-table", "servoL-table", "servoL-box", "servoL-plane", "servoJ-limit", "moveJ-limit", "fold"])
def test_a_scripted_contact_or_limit_stops_where_the_precise_controller_stops(model, script, limits, cause, same_step):
    """Within one servo period — and at the same physics step where no IK is involved (the
    reference checks' bound is exact; only a Cartesian target's IK solution may differ)."""
    fast = _stop_time(model, script, limits)
    precise = _stop_time(model, script, limits, precise=True)
    assert fast is not None and precise is not None
    assert fast[1] == precise[1] and fast[1].startswith(cause[:5]), (fast, precise)
    assert abs(fast[0] - precise[0]) <= (0.5 * C.PHYSICS_DT_S if same_step else PERIOD_S), (fast, precise)


# --- the shortcuts, one by one ---------------------------------------------------------------

def test_the_reference_bound_decides_as_the_full_check_on_random_walks(model):
    """Random reference walks near a tight box and tight joint limits, run through the fast
    check and the full one side by side: the same stop at the same step, the same state."""
    rng = np.random.default_rng(0)
    limits = ProtectiveStopLimits(box_min_m=(0.3, -0.1, 0.2), box_max_m=(0.6, 0.1, 0.4),
                                  joint_lower_rad=tuple(np.array(C.HOME_Q_RAD) - 0.25),
                                  joint_upper_rad=tuple(np.array(C.HOME_Q_RAD) + 0.25),
                                  planes=(((1.0, 1.0, 0.0), 0.25),))
    fast_ctl = Twin(model, limits=limits).controller
    ref_ctl = Twin(model, limits=limits, precise=True).controller
    full_checks = []
    real_full = fast_ctl._check_reference_full
    fast_ctl._check_reference_full = lambda q_new: (full_checks.append(1), real_full(q_new))
    stops = steps = 0
    for walk in range(40):
        q = np.array(C.HOME_Q_RAD)
        for ctl in (fast_ctl, ref_ctl):
            ctl.reset(q)
        step_size = rng.choice([1e-4, 1e-3, 1e-2])
        drift = rng.normal(0.0, step_size, 6)
        for k in range(600):
            steps += 1
            q = q + drift + rng.normal(0.0, step_size, 6)
            for ctl in (fast_ctl, ref_ctl):
                ctl._check_reference(q)
                if ctl.safety_mode == ur.SAFETY_MODE_NORMAL:
                    ctl.q_ref = q
            assert fast_ctl.safety_mode == ref_ctl.safety_mode, (walk, k)
            assert fast_ctl.stop_reason == ref_ctl.stop_reason
            if fast_ctl.safety_mode != ur.SAFETY_MODE_NORMAL:
                stops += 1
                break
            assert fast_ctl._ref_violation[1:] == ref_ctl._ref_violation[1:]
    assert stops > 20                       # the walks did reach the limits,
    assert len(full_checks) < 0.5 * steps   # and the bound spared most full checks


def test_fast_contact_forces_and_log_equal_the_reference(model):
    """Pushing the cube and pressing the table: at every step the fast per-part forces equal
    the per-contact reference's (to rounding) and the contact log is the same."""
    twin = Twin(model)
    ctl = twin.controller
    compared = 0
    real_after = ctl.after_step

    def after_step(dt):
        nonlocal compared
        log = copy.deepcopy(ctl.contact_log)
        ref = ctl._contact_forces_reference()
        ref_log, ctl.contact_log = ctl.contact_log, log
        if compared % 7 == 0:
            ctl._pair_cache.clear()   # exercise the classification as well as the lookup
        fast = ctl._contact_forces()
        assert (fast is None) == (ref is None) or (ref is not None and not ref.any())
        if ref is not None and fast is not None:
            np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9 * max(1.0, float(np.abs(ref).max())))
            compared += 1
        assert ctl.contact_log == ref_log
        real_after(dt)

    def step_by_step(limit_s, dt):   # every step through after_step
        while twin.data.time < limit_s:
            twin._step()

    ctl.after_step, ctl.run_until = after_step, step_by_step
    p = twin.receive.getActualTCPPose()
    twin.control.moveL([0.45, -0.10, 0.03, *p[3:]], 0.25, 1.2)
    twin.control.moveL([0.45, 0.03, 0.03, *p[3:]], 0.1, 1.2)        # pushes the cube
    twin.control.moveL([0.45, 0.2, 0.05, *p[3:]], 0.25, 1.2)
    twin.control.moveL([0.45, 0.2, -0.01, *p[3:]], 0.05, 1.2)       # presses the table: a stop
    twin.sleep(0.1)
    assert compared > 100 and set(ctl.contact_log) == {"cube", "table"}


def test_fast_ik_meets_the_reference_tolerance_and_verdict(model):
    kin = Twin(model).controller.kin
    ref = MjKinematics(model, kin.qadr, kin.dadr, precise=True)
    ref.set_tcp(kin.tcp_pos_tool0, kin.tcp_rot_tool0)
    rng = np.random.default_rng(1)
    q0 = np.array(C.HOME_Q_RAD)
    for _ in range(100):
        p, r = kin.tcp(q0 + rng.uniform(-0.4, 0.4, 6))
        q, ok = kin.ik(p, r, q0, max_iter=300)
        q_ref, ok_ref = ref.ik(p, r, q0, max_iter=300)
        assert ok and ok_ref
        pf, rf = kin.tcp(q)
        assert np.linalg.norm(pf - p) < 1e-7 and np.linalg.norm(rotation_error(r, rf)) < 1e-6
        assert np.abs(q - q_ref).max() < 1e-4   # the same branch
        # The quaternion entry point (servoL's) agrees with the matrix one.
        q_quat, _ = kin.ik_quat(p, rotvec_to_quat(mat_to_rotvec(r)), q0, max_iter=300)
        assert np.abs(q_quat - q).max() < 1e-6
    far = np.array([1.5, 0.0, 0.3])
    assert kin.ik(far, r, q0)[1] is False and ref.ik(far, r, q0)[1] is False


def test_the_servo_chunk_follows_the_step_recursion(model):
    """``Servo.next_reference`` (closed form, several steps at once) against ``Servo.step``
    (the per-step recursion) over retargets with several horizons and filter constants; a
    jump the speed clip acts on falls back to the recursion."""
    ctl = Twin(model).controller
    rng = np.random.default_rng(2)
    fast, ref = Servo(ctl.q_ref), Servo(ctl.q_ref)
    q_fast = q_ref = ctl.q_ref
    goal = ctl.q_ref.copy()
    for target in range(60):
        goal = goal + rng.normal(0.0, 2e-3, 6)
        horizon, lookahead, gain = rng.choice([0.002, 0.008, 0.02]), rng.choice([0.03, 0.1]), rng.choice([300, 1000])
        for s in (fast, ref):
            s.retarget(goal, horizon, lookahead, gain)
        for k in range(int(rng.integers(1, 12))):
            ctl.q_ref = q_fast
            out = fast.next_reference(ctl, C.PHYSICS_DT_S)
            q_fast = out[0] if out is not None else fast.step(ctl, C.PHYSICS_DT_S)
            ctl.q_ref = q_ref
            q_ref = ref.step(ctl, C.PHYSICS_DT_S)
            assert np.abs(q_fast - q_ref).max() < 1e-12 and fast.t == ref.t
            if out is not None:
                np.testing.assert_allclose(out[2], q_fast + ctl.act_kv_over_kp * out[1], atol=1e-12)
    ctl.q_ref = q_fast
    fast.retarget(q_fast + 1.0, 0.008, 0.1, 300)    # 1 rad away: the clip limits the speed
    assert fast.next_reference(ctl, C.PHYSICS_DT_S) is None


def test_fast_and_precise_twins_are_each_deterministic_and_agree_on_a_servo_stream(model):
    def stream(precise):
        twin = Twin(model, precise=precise, control_rate_hz=125.0)
        c, r = twin.control, twin.receive
        home = r.getActualTCPPose()
        traj = []
        for k in range(200):
            t0 = c.initPeriod()
            assert c.servoL(_offset(home, dy=0.1 * np.sin(np.pi * twin.sim_time_s)), 0, 0, PERIOD_S, 0.1, 300)
            c.waitPeriod(t0)
            traj.append(twin.data.qpos.copy())
        twin.close()
        return np.array(traj)

    fast, precise = stream(False), stream(True)
    assert np.array_equal(fast, stream(False)) and np.array_equal(precise, stream(True))
    assert np.abs(fast - precise).max() < 1e-5
