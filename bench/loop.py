"""Benchmark of the control loop's own cost, written to docs/bench-loop.md.

1. Per-decision overhead of the reliability and safety layers, the policy excluded: CQR
   scoring of K candidates, selection, the SMD distance of the state, and the safety layer's
   assessment (Pinocchio FK/Jacobian/IK) — each timed over many decisions on realistic
   shapes (K = 10, chunk 8, latent width 128 = the compact sim policy and 1024 = π0).
2. The servo stream's timing: ``Arm`` streaming servoL at 125 Hz and 500 Hz to the twin in
   wall-clock mode (``initPeriod``/``waitPeriod`` pace the loop in real time), tick period
   p50 / p99 / max and missed periods (a tick longer than 1.5 periods).

Artifacts: the shipped ``calibration/sim/{cqr,smd}`` when present, else models of the same
shapes fitted here on synthetic data (said in the output). Run:
``.venv/bin/python bench/loop.py [--decisions 500] [--stream-s 5]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reconvla_ur5.robot.arm import make_arm  # noqa: E402
from reconvla_ur5.control.config import load_config  # noqa: E402
from reconvla_ur5.reliability.cqr import CQR, features  # noqa: E402
from reconvla_ur5.reliability.selection import select  # noqa: E402
from reconvla_ur5.reliability.smd import SMD  # noqa: E402
from reconvla_ur5.conventions import ACTION_DIM, POSE_DIMS, STATE_DIM, state_from_tcp_pose, target_from_action  # noqa: E402
from reconvla_ur5.robot.ur5 import CONTROL_RATE_HZ  # noqa: E402
from reconvla_ur5.twin.twin import Twin  # noqa: E402
from reconvla_ur5.files import write_text_atomic  # noqa: E402

K, CHUNK = 10, 8


def percentiles_ms(samples_s) -> tuple[float, float, float]:
    a = np.asarray(samples_s) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def synthetic_cqr(width: int) -> CQR:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, width + ACTION_DIM)).astype(np.float32)
    d = np.abs(x[:, width:width + POSE_DIMS]).sum(axis=1) * 0.01 + rng.exponential(0.01, size=3000)
    return CQR(max_epochs=2, seed=0).fit(x[:2000], d[:2000]).calibrate(x[2000:], d[2000:])


def load_or_fit(cfg, width: int):
    notes = []
    cqr_dir, smd_dir = cfg.reliability.cqr, cfg.reliability.smd
    cqr = None
    if cqr_dir is not None and (cqr_dir / "cqr.json").is_file():
        shipped = CQR.load(cqr_dir)
        if shipped.feature_width == width + ACTION_DIM:
            cqr, _ = shipped, notes.append(f"CQR: shipped {cqr_dir.relative_to(ROOT)} (width {width})")
    if cqr is None:
        cqr = synthetic_cqr(width)
        notes.append(f"CQR: fitted here on synthetic features (width {width}; hidden (128, 128), as shipped)")
    if smd_dir is not None and (smd_dir / "smd.json").is_file():
        smd = SMD.load(smd_dir)
        notes.append(f"SMD: shipped {smd_dir.relative_to(ROOT)}")
    else:
        rng = np.random.default_rng(1)
        smd = SMD.fit(rng.normal(size=(5000, STATE_DIM)))
        smd.threshold = 4.0
        notes.append("SMD: fitted here on synthetic 8-D states")
    return cqr, smd, notes


def bench_overhead(cfg, width: int, decisions: int) -> tuple[dict, list[str]]:
    cqr, smd, notes = load_or_fit(cfg, width)
    rng = np.random.default_rng(2)
    with Twin(control_rate_hz=cfg.servo.rate_hz) as twin:
        arm = make_arm(cfg, twin)
        state = arm.read()
    t = {"cqr": [], "select": [], "smd": [], "safety": []}
    sel_rng = np.random.default_rng(3)
    for _ in range(decisions):
        actions = rng.normal(0, 0.01, size=(K, CHUNK, ACTION_DIM)).astype(np.float32)
        latents = rng.normal(size=(K, CHUNK, width)).astype(np.float32)
        t0 = time.perf_counter()
        bounds = cqr.score(features(latents[:, 0], actions[:, 0]), nonfinite="nan")
        t1 = time.perf_counter()
        chunk, _ = select(actions, bounds, "cqr", sel_rng)
        t2 = time.perf_counter()
        s8 = state_from_tcp_pose(state.tcp_pose_base, state.grip)
        smd.distance(s8)
        t3 = time.perf_counter()
        target, _ = target_from_action(state.tcp_pose_base, chunk[0])
        arm.safety.assess(state.q, state.tcp_pose_base, target)
        t4 = time.perf_counter()
        for key, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            t[key].append(dt)
    t["total"] = [sum(v) for v in zip(*t.values())]
    return {k: percentiles_ms(v) for k, v in t.items()}, notes


def bench_stream(cfg, rate_hz: float, seconds: float) -> dict:
    cfg = cfg.replace("servo", rate_hz=rate_hz)
    with Twin(clock="wall", control_rate_hz=rate_hz) as twin:
        arm = make_arm(cfg, twin)
        arm.start()
        state = arm.read()
        ticks_per_step = int(round(0.1 * rate_hz))
        periods, gaps = [], []
        t_wall = time.perf_counter()
        sim0 = twin.sim_time_s
        steps = int(round(seconds / 0.1))
        for i in range(steps):
            # a slow back-and-forth along y: 2 cm per 0.1 s step
            action = np.array([0.0, 0.02 if (i // 10) % 2 == 0 else -0.02, 0, 0, 0, 0, 0.0])
            t_step = time.perf_counter()
            sent = arm.send_action(action, state, ticks_per_step)
            periods.extend(sent.tick_periods_s)
            state = arm.read()
            # step boundary: safety assessment, gripper, state read — outside the ticks
            gaps.append(time.perf_counter() - t_step - sent.tick_periods_s.sum())
        wall = time.perf_counter() - t_wall
        sim = twin.sim_time_s - sim0
        arm.close()
    p = np.asarray(periods[1:])  # the first period includes the set-up
    period = 1.0 / rate_hz
    p50, p99, pmax = percentiles_ms(p)
    g50, g99, _ = percentiles_ms(gaps)
    return {"rate_hz": rate_hz, "ticks": p.size, "p50_ms": p50, "p99_ms": p99, "max_ms": pmax,
            "gap_p50_ms": g50, "gap_p99_ms": g99,
            "missed": int((p > 1.5 * period).sum()), "period_ms": period * 1e3,
            "wall_s": wall, "sim_s": sim}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--decisions", type=int, default=500)
    parser.add_argument("--stream-s", type=float, default=5.0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "bench-loop.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cfg = load_config()
    overhead = {}
    notes = []
    for width in (128, 1024):
        overhead[width], n = bench_overhead(cfg, width, args.decisions)
        notes += n
    streams = [bench_stream(cfg, rate, args.stream_s) for rate in CONTROL_RATE_HZ.values()]
    load = os.getloadavg()

    lines = ["# Control-loop benchmark (`bench/loop.py`)", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
             f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) while it ran; torch threads 1. "
             f"Python {platform.python_version()}. Command: `.venv/bin/python bench/loop.py "
             f"--decisions {args.decisions} --stream-s {args.stream_s}`.", "",
             "## Per-decision overhead, the policy excluded", "",
             f"K = {K} candidates, chunk {CHUNK}, {args.decisions} decisions per row; milliseconds "
             "(p50 / p99 / max). `safety` = target from the action + zones, joint margins, "
             "manipulability and Pinocchio IK of the target (enforce mode). " + "; ".join(dict.fromkeys(notes)) + ".",
             "", "| latent width | CQR score (K) | select | SMD | safety | total |", "|---|---|---|---|---|---|"]
    for width, r in overhead.items():
        cells = [f"{r[k][0]:.3f} / {r[k][1]:.3f} / {r[k][2]:.2f}" for k in ("cqr", "select", "smd", "safety", "total")]
        lines.append(f"| {width} | " + " | ".join(cells) + " |")
    lines += ["", "## Servo stream on the twin, wall-clock mode", "",
              f"`Arm.send_action` streaming servoL for {args.stream_s:.0f} s (0.1 s steps, 2 cm each), the twin "
              "stepping physics in real time on its own thread. Tick period = wall time between successive "
              "servoL cycles (initPeriod → servoL → waitPeriod); missed = ticks longer than 1.5 periods. "
              "Step gap = the time at each 0.1 s step boundary outside the ticks (safety layer, gripper, state "
              "read; the policy is not run here), p50 / p99.", "",
              "| rate | period | ticks | p50 | p99 | max | missed | step gap | sim time / wall time |",
              "|---|---|---|---|---|---|---|---|---|"]
    for s in streams:
        lines.append(f"| {s['rate_hz']:.0f} Hz | {s['period_ms']:.1f} ms | {s['ticks']} | {s['p50_ms']:.2f} ms | "
                     f"{s['p99_ms']:.2f} ms | {s['max_ms']:.2f} ms | {s['missed']} "
                     f"({100 * s['missed'] / s['ticks']:.1f} %) | {s['gap_p50_ms']:.2f} / {s['gap_p99_ms']:.2f} ms | "
                     f"{s['sim_s'] / s['wall_s']:.3f} |")
    lines += ["", "Reading: the p50 tick sits on the nominal period, so `initPeriod`/`waitPeriod` pacing works at "
              "both rates; the tails (p99, max, missed) follow the machine's load — in-process, the loop shares "
              "one Python interpreter (GIL) with the twin's physics thread, and on a shared 2-core machine "
              "other jobs preempt both. On the real arm the controller interpolates on its own box and "
              "ur_rtde's `waitPeriod` is C++. The overhead table is the reliability layer's whole cost per "
              "decision next to a policy that takes tens of milliseconds (compact, CPU) or more (π0).",
              "", "Timings depend on the machine's load; they are not asserted by any test.", ""]
    write_text_atomic(args.out, "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
