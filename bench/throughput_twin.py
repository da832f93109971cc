"""Throughput of the twin's controller: its cost per physics step, the lock-step servoL
stream against bare ``mj_step`` on the same scene, and one seeded expert episode's wall time,
for the working tree's twin and a baseline revision's side by side.

    .venv/bin/python bench/throughput_twin.py [--out docs/bench-throughput-twin.md]
        [--seconds 2] [--rounds 5] [--episode-rounds 5] [--baseline-rev 135ecbf]

Every figure is a median over ``--rounds`` rounds. The new and the baseline code run in
separate worker processes that alternate (new, baseline, new, baseline, ...), and inside a
worker every case alternates with bare ``mj_step`` (ABAB), so that a burst of load from other
processes on the machine lands on both sides of a ratio. The baseline worker imports the
baseline's ``reconvla_ur5/twin/{controller,twin,backend,constants}.py`` (``git show REV:...``)
in place of the working tree's; everything else is the working tree's.

Cases (sim clock, the bench/twin.py scene: UR5, gripper, table, four objects):

* bare mj_step: ``mujoco.mj_step`` on the twin's own MjData with the arm's references held
  (the same scene and state as "hold", no controller);
* hold: the twin advancing with no motion (controller idle: gripper loop, contact check);
* servoL 125 Hz: the lock-step stream of bench/twin.py (servoL + waitPeriod every 8 ms,
  a 0.5 Hz sine of ±0.1 m along y);
* expert episode: ``envs.demos.run_expert_episode`` on red_container_near_blue_bin,
  seed 11, without rendering (the twin's and the expert's share of an episode).

For bench/throughput.py: ``measure_controller(seconds, rounds)`` and ``measure_episode(...)``
measure the code this process imported and return plain dicts.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.abc
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
BASELINE_REV = "135ecbf"   # the twin before issue #18's controller work
BASELINE_MODULES = ("controller", "twin", "backend", "constants")
EPISODE_TASK, EPISODE_SEED = "red_container_near_blue_bin", 11
REPLAY = "bare mj_step, the servo stream's motion"
CB_RATE_HZ = 125.0   # the sim cell's servo rate (configs/sim.toml), ur5.CONTROL_RATE_HZ["cb"]


# --- the baseline's twin modules in place of the working tree's -----------------------------

class _BaselineTwin(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves ``reconvla_ur5.twin.<module>`` from source texts of another revision."""

    def __init__(self, sources: dict[str, tuple[str, str]]):
        self.sources = sources   # full module name → (origin, source)

    def find_spec(self, fullname, path=None, target=None):
        if fullname in self.sources:
            return importlib.util.spec_from_loader(fullname, self, origin=self.sources[fullname][0])
        return None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        origin, source = self.sources[module.__name__]
        exec(compile(source, origin, "exec"), module.__dict__)


def install_baseline(rev: str) -> None:
    """Make this process import the twin's modules at ``rev`` (call before importing them)."""
    sources = {}
    for name in BASELINE_MODULES:
        path = f"reconvla_ur5/twin/{name}.py"
        text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], check=True,
                              capture_output=True, text=True).stdout
        sources[f"reconvla_ur5.twin.{name}"] = (f"{rev}:{path}", text)
    sys.meta_path.insert(0, _BaselineTwin(sources))


# --- cases ------------------------------------------------------------------------------------

def _objects():
    from reconvla_ur5.twin.scene import ObjectSpec

    return [  # bench/twin.py's four tabletop objects
        ObjectSpec("cube", "box", (0.02, 0.02, 0.02), 0.1, (0.8, 0.1, 0.1, 1.0), (0.45, 0.0, 0.02)),
        ObjectSpec("can", "cylinder", (0.03, 0.05), 0.2, (0.1, 0.1, 0.8, 1.0), (0.55, 0.15, 0.05)),
        ObjectSpec("block", "box", (0.03, 0.015, 0.02), 0.1, (0.1, 0.7, 0.1, 1.0), (0.40, -0.2, 0.02)),
        ObjectSpec("puck", "cylinder", (0.035, 0.015), 0.1, (0.9, 0.8, 0.1, 1.0), (0.60, -0.1, 0.015)),
    ]


def _bare(twin, seconds: float) -> tuple[float, float]:
    """(wall s, CPU s) per ``mj_step`` on the twin's own data, references held, no controller."""
    import mujoco

    model, data = twin.model, twin.data
    n = int(round(seconds / twin.dt_s))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        mujoco.mj_step(model, data)
    return (time.perf_counter() - t0) / n, (time.process_time() - c0) / n


def _hold(twin, seconds: float) -> None:
    twin.sleep(seconds)


def _servol(twin, seconds: float) -> None:
    import numpy as np

    c, r = twin.control, twin.receive
    home = r.getActualTCPPose()
    period = 1.0 / c.frequency
    t_end = twin.sim_time_s + seconds
    while twin.sim_time_s < t_end:
        t0 = c.initPeriod()
        y = 0.1 * np.sin(2 * np.pi * 0.5 * twin.sim_time_s)
        assert c.servoL([home[0], home[1] + y, *home[2:]], 0, 0, period, 0.1, 300)
        c.waitPeriod(t0)


def _case(twin, run, seconds: float) -> tuple[float, float]:
    """(wall s, CPU s) per physics step while ``run`` advances the sim clock by ``seconds``."""
    t_sim0, t0, c0 = twin.sim_time_s, time.perf_counter(), time.process_time()
    run(twin, seconds)
    steps = (twin.sim_time_s - t_sim0) / twin.dt_s
    return (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps


def _servo_held(twin, seconds: float) -> None:
    """One servoL, then periods of waitPeriod only: the servo filter holds the target."""
    c = twin.control
    assert c.servoL(twin.receive.getActualTCPPose(), 0, 0, 1.0 / c.frequency, 0.1, 300)
    t_end = twin.sim_time_s + seconds
    while twin.sim_time_s < t_end:
        c.waitPeriod(c.initPeriod())


def _bare_replay(twin, seconds: float) -> tuple[float, float]:
    """(wall s, CPU s) per step of bare ``mj_step`` replaying the actuator commands a servoL
    stream wrote, from the same state: the physics of the stream's motion, no controller."""
    import copy

    import mujoco

    start = copy.copy(twin.data)
    commands, real_step = [], mujoco.mj_step

    def recording_step(model, data, *args):
        commands.append(data.ctrl.copy())
        real_step(model, data, *args)

    mujoco.mj_step = recording_step
    try:
        _servol(twin, seconds)
    finally:
        mujoco.mj_step = real_step
    model, data = twin.model, start
    ctrl = data.ctrl
    t0, c0 = time.perf_counter(), time.process_time()
    for row in commands:
        ctrl[:] = row
        real_step(model, data)
    return (time.perf_counter() - t0) / len(commands), (time.process_time() - c0) / len(commands)


CASES = {"hold": _hold, "bare mj_step, the servo stream's motion": None,
         "servoL 125 Hz, target held": _servo_held, "servoL 125 Hz": _servol}


def measure_controller(seconds: float = 2.0, rounds: int = 5) -> dict:
    """Per case and round: bare ``mj_step`` on a fresh twin's data (settled, references held),
    then the case on the same twin after a reset, wall and CPU time per physics step. Returns
    the medians: µs per step, the controller's µs per step (case − bare), the real-time factor,
    and ``vs_bare`` / ``vs_bare_cpu``: the case's speed over bare ``mj_step``'s, each round's
    ratio taken between neighbouring runs, then the median."""
    from reconvla_ur5.twin.scene import build_scene
    from reconvla_ur5.twin.twin import Twin

    model = build_scene(_objects())
    rows = {name: [] for name in CASES}
    for _ in range(rounds):
        for name, run in CASES.items():
            twin = Twin(model, control_rate_hz=CB_RATE_HZ)   # waitPeriod = 8 ms, as the sim cell
            twin.sleep(0.1)   # settle the objects
            bare = _bare(twin, seconds)
            twin.reset()
            twin.sleep(0.1)
            case = _bare_replay(twin, seconds) if run is None else _case(twin, run, seconds)
            twin.close()
            rows[name].append((bare, case))
    dt = model.opt.timestep
    med = statistics.median
    bare_all = [b for r in rows.values() for b, _ in r]
    out = {"physics_dt_s": dt, "seconds": seconds, "rounds": rounds,
           "bare mj_step": {"us_per_step": 1e6 * med(b[0] for b in bare_all),
                            "cpu_us_per_step": 1e6 * med(b[1] for b in bare_all),
                            "real_time_factor": dt / med(b[0] for b in bare_all)},
           "cases": {}}
    for name, r in rows.items():
        out["cases"][name] = {
            "us_per_step": 1e6 * med(c[0] for _, c in r),
            "cpu_us_per_step": 1e6 * med(c[1] for _, c in r),
            "controller_us_per_step": 1e6 * med(c[0] - b[0] for b, c in r),
            "controller_cpu_us_per_step": 1e6 * med(c[1] - b[1] for b, c in r),
            "real_time_factor": dt / med(c[0] for _, c in r),
            "vs_bare": med(b[0] / c[0] for b, c in r),
            "vs_bare_cpu": med(b[1] / c[1] for b, c in r),
        }
    return out


class _ExpertPolicy:
    """The privileged scripted expert as a policy (one action per chunk, K copies), as
    tests/envs/test_success_on_twin.py drives the control loop: a policy that costs nothing."""

    chunk_size, latent_dim = 1, 4

    def __init__(self, env):
        self.env = env
        self.expert = None

    def reset(self):
        self.expert = None

    def sample(self, observation, k, generator):
        import numpy as np

        from reconvla_ur5.conventions import action_from_target
        from reconvla_ur5.envs.expert import ScriptedExpert
        from reconvla_ur5.policy.protocol import Candidates

        robot = self.env.arm.read()
        if self.expert is None:
            self.expert = ScriptedExpert(self.env.task)
            self.expert.reset(self.env.privileged_state(robot))
        target, grip = self.expert.act(self.env.privileged_state(robot))
        a = action_from_target(robot.tcp_pose_base, target, grip)
        return Candidates(np.tile(a, (k, 1, 1)), np.zeros((k, 1, self.latent_dim), np.float32),
                          {"prefix": 0.0, "denoise": 0.0, "total": 0.0})


def measure_episode(task: str = EPISODE_TASK, seed: int = EPISODE_SEED, rounds: int = 3,
                    render: bool = False, loop: bool = False) -> dict:
    """Wall time of one seeded episode (median of ``rounds`` after one warm-up), its steps and
    verdict. ``loop=False``: ``run_expert_episode`` (the scripted expert through ``TaskEnv``,
    ``render`` the two cameras per decision). ``loop=True``: ``run_twin_episode``, the control
    loop as a trial runs it (wrist camera, records written to a temporary folder), with the
    expert as a free policy (``_ExpertPolicy``): the whole loop's time less the policy's."""
    import tempfile

    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.envs import tasks as T
    from reconvla_ur5.envs.task_env import TaskEnv

    if loop:
        cfg = load_config().replace("reliability", mode="default", k=1, smd_gate=False, cqr=None, smd=None)
        cfg = cfg.replace("loop", cameras=("wrist",))
    else:
        cfg = load_config()
    env = TaskEnv(cfg)
    walls, result = [], None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(rounds + 1):   # the first is the warm-up
                t0 = time.perf_counter()
                if loop:
                    from reconvla_ur5.control.episode import run_twin_episode

                    r = run_twin_episode(cfg, env, (_ExpertPolicy(env), None, None, None), T.load_task(task),
                                         "standard", seed, Path(tmp) / f"ep{i}")
                    result = {"steps": r.steps, "success": bool(r.success)}
                else:
                    from reconvla_ur5.envs.demos import run_expert_episode

                    ep = run_expert_episode(env, T.load_task(task), "standard", seed, render=render)
                    result = {"steps": ep["steps"], "success": ep["success"]}
                if i:
                    walls.append(time.perf_counter() - t0)
            sim_s = env.twin.sim_time_s
    finally:
        env.close()
    return {"task": task, "seed": seed, "render": render, "loop": loop, "rounds": rounds,
            "wall_s": statistics.median(walls), "walls_s": walls, "sim_s": sim_s, **result}


# --- the side-by-side driver ------------------------------------------------------------------

EPISODE_KINDS = {"expert": {"loop": False}, "loop": {"loop": True}}


def _worker(args) -> int:
    if args.worker == "baseline":
        install_baseline(args.baseline_rev)
    import reconvla_ur5.twin.controller as ctl_mod

    result = {"impl": args.worker, "controller_origin": getattr(ctl_mod.__spec__, "origin", "?")}
    if args.what == "controller":
        result["controller"] = measure_controller(args.seconds, 1)
    else:
        result["episode"] = measure_episode(rounds=1, **EPISODE_KINDS[args.what])
    print(json.dumps(result))
    return 0


def _run_worker(impl: str, what: str, args) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", impl, "--what", what,
           "--seconds", str(args.seconds), "--baseline-rev", args.baseline_rev]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {impl}/{what} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _median_of(runs: list[dict], *path) -> dict:
    rows = []
    for r in runs:
        row = r
        for key in path:
            row = row[key]
        rows.append(row)
    return {k: statistics.median(row[k] for row in rows) for k in rows[0] if isinstance(rows[0][k], (int, float))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/bench-throughput-twin.md"))
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per case and round")
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds of the controller cases")
    parser.add_argument("--episode-rounds", type=int, default=5, help="alternating rounds of each episode kind")
    parser.add_argument("--baseline-rev", default=BASELINE_REV, help="git revision of the old twin")
    parser.add_argument("--worker", choices=("new", "baseline"), help=argparse.SUPPRESS)
    parser.add_argument("--what", choices=("controller", *EPISODE_KINDS), default="controller", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return _worker(args)
    if args.seconds <= 0 or args.rounds <= 0 or args.episode_rounds <= 0:
        print("bench/throughput_twin.py: --seconds, --rounds and --episode-rounds must be > 0", file=sys.stderr)
        return 2

    impls = ("new", "baseline")
    load0 = os.getloadavg()
    runs = {impl: [] for impl in impls}
    for _ in range(args.rounds):
        for impl in impls:
            runs[impl].append(_run_worker(impl, "controller", args))
    episodes = {kind: {impl: [] for impl in impls} for kind in EPISODE_KINDS}
    for _ in range(args.episode_rounds):
        for kind in EPISODE_KINDS:
            for impl in impls:
                episodes[kind][impl].append(_run_worker(impl, kind, args)["episode"])
    load1 = os.getloadavg()

    import mujoco

    fmt = ", ".join
    bare = {impl: _median_of(runs[impl], "controller", "bare mj_step") for impl in impls}
    cases = {impl: {name: _median_of(runs[impl], "controller", "cases", name) for name in CASES} for impl in impls}
    lines = [
        "# Twin controller throughput (issue #18)",
        "",
        f"`.venv/bin/python bench/throughput_twin.py --seconds {args.seconds:g} --rounds {args.rounds} "
        f"--episode-rounds {args.episode_rounds} --baseline-rev {args.baseline_rev}` — "
        f"{datetime.date.today().isoformat()}, {platform.processor() or platform.machine()} "
        f"({_cpu_model()}), {os.cpu_count()} cores, Python {platform.python_version()}, MuJoCo "
        f"{mujoco.__version__}. Load average (1, 5, 15 min) at the start {fmt(f'{v:.1f}' for v in load0)}, "
        f"at the end {fmt(f'{v:.1f}' for v in load1)}: a shared machine, so read the ratios (each taken "
        "between neighbouring runs in one process, then the median) rather than the absolute times.",
        "",
        "\"new\" is the working tree's twin, \"baseline\" the twin at "
        f"`{args.baseline_rev}` (its controller, twin, backend and constants modules; everything else "
        "shared), each in its own worker process, the two alternating. Scene: UR5, gripper, table and "
        "four objects (bench/twin.py's); physics step 2 ms; sim clock; servo rate 125 Hz.",
        "",
        "## Per physics step",
        "",
        "| case | code | wall µs/step | CPU µs/step | controller µs/step (wall) | vs bare mj_step (wall) "
        "| vs bare mj_step (CPU) | real-time factor |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for impl in impls:
        b = bare[impl]
        lines.append(f"| bare mj_step | {impl} | {b['us_per_step']:.1f} | {b['cpu_us_per_step']:.1f} | — | 1.00 | "
                     f"1.00 | {b['real_time_factor']:.1f}x |")
    for name in CASES:
        for impl in impls:
            c = cases[impl][name]
            lines.append(f"| {name} | {impl} | {c['us_per_step']:.1f} | {c['cpu_us_per_step']:.1f} | "
                         f"{c['controller_us_per_step']:.1f} | {c['vs_bare']:.2f} | {c['vs_bare_cpu']:.2f} | "
                         f"{c['real_time_factor']:.1f}x |")
    lines += [
        "",
        "\"vs bare mj_step\": the case's speed (simulated seconds per second) over bare `mj_step`'s on the "
        "same twin's data (settled, arm references held) measured right before it in the same worker; "
        "\"CPU\" takes the process's CPU time instead of wall time, which leaves out the time the "
        "scheduler gave to other processes. Issue #18 asks ≥ 0.6 for the servoL stream. \"controller "
        "µs/step\": the case's wall time per step less bare `mj_step`'s; for servoL it includes the servoL "
        "call (its IK) and waitPeriod, spread over the four steps of a period. \"bare mj_step, the servo "
        "stream's motion\": `mj_step` alone replaying the actuator commands a servoL stream wrote (from the "
        "same state): what the moving arm costs the physics itself. \"target held\": the stream's steps "
        "without its servoL calls (the servo filter holding one target): the per-step controller alone.",
        "",
        f"For the new code, servoL stream over the replay of its own motion: "
        f"{cases['new']['servoL 125 Hz']['vs_bare_cpu'] / cases['new'][REPLAY]['vs_bare_cpu']:.2f} (CPU); "
        f"baseline {cases['baseline']['servoL 125 Hz']['vs_bare_cpu'] / cases['baseline'][REPLAY]['vs_bare_cpu']:.2f}.",
        "",
        "## One seeded episode",
        "",
        "| episode | code | wall s (median) | each round | steps | success | new / baseline |",
        "|---|---|---:|---|---:|---|---:|",
    ]
    descriptions = {"expert": "scripted expert (`run_expert_episode`, no rendering)",
                    "loop": "control loop (`run_twin_episode`, wrist camera, the expert as a free policy)"}
    ratios = {}
    for kind in EPISODE_KINDS:
        eps = episodes[kind]
        ratios[kind] = statistics.median(n["wall_s"] / b["wall_s"] for n, b in zip(eps["new"], eps["baseline"]))
        for impl in impls:
            e = eps[impl]
            walls = fmt(f"{x['wall_s']:.2f}" for x in e)
            first = impl == impls[0]
            lines.append(f"| {descriptions[kind] if first else ''} | {impl} | "
                         f"{statistics.median(x['wall_s'] for x in e):.2f} | {walls} | {e[0]['steps']} | "
                         f"{all(x['success'] for x in e)} | {f'{ratios[kind]:.2f}' if first else ''} |")
    lines += [
        "",
        f"{EPISODE_TASK}, seed {EPISODE_SEED}, standard condition; \"new / baseline\": the median of the "
        "per-round ratios of wall times. The loop episode's time is the whole loop's less its policy "
        "(the expert costs microseconds): with a real policy, add its inference time per decision.",
        "",
        *NOTES,
    ]
    text = "\n".join(lines)
    from reconvla_ur5.files import write_text_atomic

    write_text_atomic(args.out, text)
    print(text)
    return 0


NOTES = """## What the new controller does (`reconvla_ur5/twin/controller.py`)

- **Servo references a target at a time.** While the joint-speed clip is inactive, the servo
  filter's per-step recursion has a closed form: one small matrix product (cached coefficients)
  gives every step's reference, its speed and the actuator command up to the target's horizon
  (4 steps at 125 Hz); the steps then run inline in `Controller.run_until` without re-entering
  `tick`. Where the clip could act, the per-step recursion runs as before.
- **Reference checks under a bound.** A reference checked in full (forward kinematics) is kept
  with its margins to the joint limits and to the TCP boundary; a later reference within
  Σ|Δq| of the joint margin and Σ reach_j·|Δq_j| of the boundary margin (reach_j: the chain's
  length from joint j to the TCP) is inside for certain, so it is not checked again; otherwise the
  full check runs. The verdict is the full check's at every step: a reference leaving the limits
  or the box stops at the same physics step as before.
- **IK once per target, warm-started.** servoL solves the same damped least squares to the same
  tolerance (1 µm, 10 µrad), seeded by extrapolating the last three goals (it was the last goal),
  with the pose error in floats, MuJoCo's Cholesky, the previous target's Jacobian for the first
  step, and no IK at all for a repeated target. Typically two forward kinematics and one step.
- **Contact forces in C.** The contact list's geom pairs are classified once per distinct set
  (a dict keyed by the pairs); the per-part net forces are MuJoCo's per-body contact wrenches
  (`mj_rnePostConstraint`) summed per part; the contact log takes each contact's normal force
  from `efc_force`, so it is the same log (first time, peak normal force per touched body, the
  part at the peak). The force filter and the force limit still run every physics step (500 Hz,
  the e-series controller's rate; more than the CB's 125 Hz).
- **Not done: `mj_step(nstep=n)`.** The gripper's force loop feeds back the finger position and
  speed every 2 ms step and the force check must see every step's contacts, so no controller
  output is constant over several steps; holding the gripper command would change its dynamics.
- `Twin(precise=True)` / `Controller(precise=True)` keep the per-step code bit for bit (checked
  against the baseline on 12 seeded expert episodes and 11 scripted stops); the fast mode is tested
  against it in `tests/twin/test_fast_controller.py` (trajectories within 0.1 mm, stops at the same
  step or within one servo period, the same contact log).

## Why the servoL stream stays near 0.45 of bare mj_step here

A servo period is four 40 µs physics steps and, in Python, the servoL call (argument checks,
the IK: two forward kinematics and a Newton step, the filter's retarget) and a new reference
chunk; each step adds the gripper loop and the contact-list lookup. Timed alone these come to
~60–80 µs a period, but interleaved with `mj_step` each side runs slower than alone (the CPU's
caches and predictors are shared between MuJoCo's solver and the interpreter; on this 2-vCPU
VM with other jobs running the effect is large): the rows above show it. The physics of the moving
arm alone (\"the servo stream's motion\") costs a few percent; the per-step controller with the
target held keeps ~0.55–0.6; the servoL calls take the rest. Reaching 0.6 would take the per-step
controller and the IK out of the interpreter (a compiled `mjcb_control`, or numba), which this
change does not do.
""".splitlines()


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "?"


if __name__ == "__main__":
    sys.exit(main())
