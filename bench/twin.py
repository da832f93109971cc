"""Benchmark the MuJoCo twin's robot side: physics real-time factor and render time per frame.

    .venv/bin/python bench/twin.py [--out docs/bench-twin.md] [--seconds 2] [--rounds 3] [--frames 100]

Physics: simulated seconds per wall-clock second (sim clock) while the arm holds still,
runs moveL, streams servoL at 125 Hz and speedL, next to bare ``mj_step`` on the same
model (the controller's share is the difference). Rendering: wall time per 128x128 frame
for the ``scene`` and ``wrist`` cameras with the cell's settings (no shadows, since the
DART-trained policy; offsamples 0) and, side by side, with the earlier 1024 shadow map, a
512 one and MuJoCo's default 4096 one.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from reconvla_ur5.conventions import CAMERAS  # noqa: E402
from reconvla_ur5.robot.ur5 import CONTROL_RATE_HZ  # noqa: E402
from reconvla_ur5.twin.scene import ObjectSpec, SceneOptions, build_scene  # noqa: E402
from reconvla_ur5.twin.twin import Twin  # noqa: E402
from reconvla_ur5.files import write_text_atomic  # noqa: E402

# Four tabletop objects, as a task scene has.
OBJECTS = [
    ObjectSpec("cube", "box", (0.02, 0.02, 0.02), 0.1, (0.8, 0.1, 0.1, 1.0), (0.45, 0.0, 0.02)),
    ObjectSpec("can", "cylinder", (0.03, 0.05), 0.2, (0.1, 0.1, 0.8, 1.0), (0.55, 0.15, 0.05)),
    ObjectSpec("block", "box", (0.03, 0.015, 0.02), 0.1, (0.1, 0.7, 0.1, 1.0), (0.40, -0.2, 0.02)),
    ObjectSpec("puck", "cylinder", (0.035, 0.015), 0.1, (0.9, 0.8, 0.1, 1.0), (0.60, -0.1, 0.015)),
]


def _rtf(twin: Twin, run, seconds: float) -> float:
    """Simulated seconds per wall second while ``run(twin, t_end)`` advances the sim clock."""
    t_sim0, t0 = twin.sim_time_s, time.perf_counter()
    run(twin, t_sim0 + seconds)
    return (twin.sim_time_s - t_sim0) / (time.perf_counter() - t0)


def _hold(twin: Twin, t_end: float) -> None:
    twin.wait_until(t_end)


def _movel(twin: Twin, t_end: float) -> None:
    c, r = twin.control, twin.receive
    home = r.getActualTCPPose()
    far = [home[0] + 0.15, home[1] + 0.1, home[2] - 0.2, *home[3:]]
    while twin.sim_time_s < t_end:
        assert c.moveL(far, 0.25, 1.2) and c.moveL(home, 0.25, 1.2)


def _servol(twin: Twin, t_end: float) -> None:
    c, r = twin.control, twin.receive
    home = r.getActualTCPPose()
    period = 1.0 / CONTROL_RATE_HZ["cb"]
    while twin.sim_time_s < t_end:
        t0 = c.initPeriod()
        y = 0.1 * np.sin(2 * np.pi * 0.5 * twin.sim_time_s)
        assert c.servoL([home[0], home[1] + y, *home[2:]], 0, 0, period, 0.1, 300)
        twin.wait_until(t0 + period)


def _speedl(twin: Twin, t_end: float) -> None:
    c = twin.control
    sign = 1.0
    while twin.sim_time_s < t_end:
        assert c.speedL([0.0, 0.1 * sign, 0.0, 0, 0, 0], 1.0)
        twin.sleep(1.0)
        sign = -sign
    c.speedStop()


def _bare_mj_step(model: mujoco.MjModel, seconds: float) -> float:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    n = int(seconds / model.opt.timestep)
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(model, data)
    return n * model.opt.timestep / (time.perf_counter() - t0)


def _render_ms(twin: Twin, camera: str, frames: int) -> float:
    """Median wall time of one frame (robust to bursts of load from other processes)."""
    twin.render(camera)  # context and buffers
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        twin.render(camera)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/bench-twin.md"))
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per physics case and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; each case keeps its best")
    parser.add_argument("--frames", type=int, default=100, help="frames per render case")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.frames <= 0 or args.rounds <= 0:
        print("bench/twin.py: --seconds, --rounds and --frames must be > 0", file=sys.stderr)
        return 2

    model = build_scene(OBJECTS)
    # Rounds interleave the cases and each keeps its best round, so that a burst of load
    # from other processes on the machine does not skew one row against another.
    cases = (("bare mj_step (no controller)", None), ("hold (controller idle)", _hold),
             ("moveL back and forth", _movel), ("servoL stream at 125 Hz", _servol), ("speedL", _speedl))
    physics = {name: 0.0 for name, _ in cases}
    for _ in range(args.rounds):
        for name, run in cases:
            if run is None:
                rtf = _bare_mj_step(model, args.seconds)
            else:
                twin = Twin(model)
                rtf = _rtf(twin, run, args.seconds)
                twin.close()
            physics[name] = max(physics[name], rtf)

    render = {}
    for label, opts in (("cell settings (no shadows, offsamples 0)", SceneOptions()),
                        ("shadows, shadowsize 1024 (the cell's before)", SceneOptions(cast_shadows=True)),
                        ("shadows, shadowsize 512", SceneOptions(cast_shadows=True, shadowsize=512)),
                        ("shadows, MuJoCo default map 4096", SceneOptions(cast_shadows=True, shadowsize=4096))):
        twin = Twin(build_scene(OBJECTS, opts), options=opts)
        render[label] = {cam: _render_ms(twin, cam, args.frames) for cam in CAMERAS}
        twin.close()

    # Per-episode set-up as the episode code pays it: a fresh scene and twin, the first frame.
    t0 = time.perf_counter()
    twin = Twin(objects=OBJECTS)
    t1 = time.perf_counter()
    twin.render("scene")
    t2 = time.perf_counter()
    twin.close()
    setup_ms = {"build_scene + Twin()": 1e3 * (t1 - t0), "first render (GL context)": 1e3 * (t2 - t1)}

    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = [
        "# Twin benchmark (robot side)",
        "",
        f"`.venv/bin/python bench/twin.py --seconds {args.seconds:g} --rounds {args.rounds} --frames {args.frames}` — "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, MuJoCo {mujoco.__version__}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}; scene with the UR5, gripper, table and {len(OBJECTS)} objects; "
        f"physics step {model.opt.timestep * 1e3:g} ms, controller every step. All figures from one run; "
        f"load average at the end {load} (the machine is shared: compare rows, not runs).",
        "",
        "## Physics real-time factor (simulated s per wall s, sim clock; best of the rounds)",
        "",
        "| case | real-time factor | vs bare mj_step |",
        "|---|---:|---:|",
    ]
    bare = physics["bare mj_step (no controller)"]
    lines += [f"| {name} | {rtf:.1f}x | {rtf / bare:.2f} |" for name, rtf in physics.items()]
    lines += ["", "## Render time per frame, 128x128 RGB (ms, median)", "",
              "| settings | scene | wrist |", "|---|---:|---:|"]
    lines += [f"| {label} | {ms['scene']:.2f} | {ms['wrist']:.2f} |" for label, ms in render.items()]
    lines += ["", "## Per-episode set-up (ms)", "", "| step | ms |", "|---|---:|"]
    lines += [f"| {name} | {ms:.0f} |" for name, ms in setup_ms.items()]
    lines += ["", "Notes: the real-time factor is simulated seconds per wall second in the sim clock (what CI "
              "and demo recording see; the wall clock runs at 1x by construction). The controller runs every "
              "2 ms step in Python: a moveL solves damped-least-squares IK on MuJoCo's Jacobian each step, "
              "servoL once per streamed target, and every step sums the contact forces on the robot "
              "(mj_contactForce) for the force limit. Rendering is MuJoCo's EGL renderer on the CPU (Mesa "
              "llvmpipe) here; the shadow map size dominates its cost.",
              "", "## Demonstrations", "",
              "Demonstrations recorded per minute are measured on the recording side: "
              "`bench/demos.py`, figures in `docs/bench-demos.md`.", ""]
    text = "\n".join(lines)
    write_text_atomic(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
