"""twin-server benchmark with the real ur_rtde 1.6.5 client; writes docs/bench-rtde.md.

For each condition — the machine as it is ("idle": nothing of ours besides the server and the
client) and with one core loaded (a busy-looping process) — one twin-server subprocess on a
free 127.x address and, in client subprocesses:

* command round trip: ``getForwardKinematics()`` — a non-motion command through the whole
  handshake (wait for ready, send the command, wait for "done", send NO_CMD);
* the receive stream: distinct ``timestamp`` values seen by RTDEReceiveInterface per second
  (the achieved data rate) and the spread of their steps (server-side stamps) and of their
  arrival times at the client (jitter);
* servoL streamed with ``initPeriod``/``waitPeriod`` at 500 Hz: achieved loop rate and late
  periods (> 1.5 periods);
* in-process, the server's cost of one tick that builds ur_rtde's default 58-variable
  receive package and its 13-variable control package (sim-clock twin, no sockets).

The two conditions run back to back in one invocation, so their ratio is measured side by
side. Timings depend on what else the machine runs: the load average is recorded.

    .venv/bin/python bench/rtde.py [--count 300] [--duration-s 3] [--out docs/bench-rtde.md]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test harness: tests/support
from support.twin_server import client_command, free_loopback_host, start_twin_server

CLIENT_TIMEOUT_S = 120.0


def _client(scenario: str, host: str, *args: str) -> dict:
    cmd = client_command(scenario, host, *args)
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=CLIENT_TIMEOUT_S)
    if done.returncode != 0:
        raise RuntimeError(f"{scenario} failed:\n{done.stdout}\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _ms(values) -> dict:
    a = np.asarray(values) * 1e3
    return {"p50": float(np.median(a)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean()), "std": float(a.std())}


def _burner():
    """One busy-looping process: one core loaded."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def measure(label: str, count: int, duration_s: float, load: bool) -> dict:
    burner = _burner() if load else None
    try:
        with start_twin_server(free_loopback_host()) as server:
            rt = _client("round_trip", server.host, "--count", str(count), "--duration-s", str(duration_s))
            servo = _client("servol", server.host, "--rate-hz", "500", "--duration-s", str(duration_s))
    finally:
        if burner is not None:
            burner.terminate()
            burner.wait(timeout=5)
    steps = np.asarray(rt["server_steps_s"])
    return {"label": label, "loadavg": os.getloadavg(), "rtt": _ms(rt["rtt_s"]),
            "rate_hz": (len(steps) + 1) / rt["duration_s"], "server_step": _ms(steps),
            "arrival_step": _ms(rt["arrival_steps_s"]),
            "missed_ticks": int(np.clip(np.round(steps / 0.002) - 1, 0, None).sum()),
            "servo_rate_hz": servo["loop_rate_hz"], "servo_late": servo["late_periods"],
            "servo_calls": servo["calls"], "servo_final_err_mm": servo["final_err_m"] * 1e3}


class _NullConn:
    """Takes stream packages and drops them (the tick's cost without sockets)."""

    def offer(self, data: bytes) -> bool:
        return True


def tick_cost_us(ticks: int = 2000) -> float:
    """Mean cost (µs) of a controller tick serving ur_rtde's receive and control recipes."""
    import time

    from reconvla_ur5.twin.server.control_box import ControlBox, Session
    from reconvla_ur5.twin.server.twin_port import TwinPort
    from reconvla_ur5.twin.twin import Twin

    with Twin(clock="sim") as twin:
        box = ControlBox(TwinPort(twin))
        for names in (RECEIVE_DEFAULTS, CONTROL_OUTPUTS):
            session = Session(_NullConn())
            if box.setup_outputs(session, list(names), 500.0)[0] == 0:
                raise RuntimeError(f"recipe refused: {names}")
            box.start_session(session)
        t0 = time.perf_counter()
        for _ in range(ticks):
            box.tick()
        return (time.perf_counter() - t0) / ticks * 1e6


# The output recipes ur_rtde 1.6.5 sets up (captured from its set-up requests).
RECEIVE_DEFAULTS = (
    "timestamp target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_current "
    "joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force target_TCP_pose target_TCP_speed "
    "actual_digital_input_bits joint_temperatures actual_execution_time robot_mode joint_mode safety_mode "
    "actual_tool_accelerometer speed_scaling target_speed_fraction actual_momentum actual_main_voltage "
    "actual_robot_voltage actual_robot_current actual_joint_voltage actual_digital_output_bits runtime_state "
    "standard_analog_input0 standard_analog_input1 standard_analog_output0 standard_analog_output1 "
    "robot_status_bits safety_status_bits ft_raw_wrench payload payload_cog payload_inertia output_int_register_2 "
    + " ".join(f"output_int_register_{i}" for i in range(12, 20)) + " "
    + " ".join(f"output_double_register_{i}" for i in range(12, 20))
).split()
CONTROL_OUTPUTS = ("timestamp robot_status_bits safety_status_bits runtime_state "
                   + " ".join(f"output_int_register_{i}" for i in range(3))
                   + " " + " ".join(f"output_double_register_{i}" for i in range(6))).split()


def _cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def render(results: list[dict], args) -> str:
    idle, loaded = results
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# twin-server benchmark (ur_rtde 1.6.5 client over loopback)",
        "",
        f"Measured {when} by `.venv/bin/python bench/rtde.py --count {args.count} --duration-s {args.duration_s}` "
        f"on {os.cpu_count()} × {_cpu_model()}, Python {platform.python_version()}. "
        "One twin-server subprocess (e-series, 500 Hz tick, MuJoCo physics in wall-clock mode) and "
        "ur_rtde clients in other subprocesses. The machine is shared: the 1-minute load average at "
        f"the end of each condition was {idle['loadavg'][0]:.2f} (\"idle\") and {loaded['loadavg'][0]:.2f} "
        "(one extra busy-looping process); \"idle\" means nothing of ours beyond server and client, not an "
        "idle machine. Both conditions ran back to back in this one invocation.",
        "",
        "## Command round trip: `getForwardKinematics()` (ms)",
        "",
        "| condition | p50 | p90 | p99 | max | mean |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        t = r["rtt"]
        lines.append(f"| {r['label']} | {t['p50']:.2f} | {t['p90']:.2f} | {t['p99']:.2f} | {t['max']:.2f} "
                     f"| {t['mean']:.2f} |")
    lines += [
        "",
        f"Ratio loaded / idle of the median: {loaded['rtt']['p50'] / idle['rtt']['p50']:.2f}×. "
        "A round trip is at least two controller ticks (the script sees the command on its next "
        "cycle, the client sees \"done\" in the next data package), i.e. ≥ 4 ms at 500 Hz, "
        "before the client's 1 ms polling sleep.",
        "",
        "## Receive stream (RTDEReceiveInterface, 500 Hz requested)",
        "",
        "| condition | packages/s seen | ticks not seen | server step p50 / p99 / max (ms) | arrival step std / p99 / max (ms) |",
        "|---|---:|---:|---|---|",
    ]
    for r in results:
        s, a = r["server_step"], r["arrival_step"]
        lines.append(f"| {r['label']} | {r['rate_hz']:.1f} | {r['missed_ticks']} | {s['p50']:.3f} / {s['p99']:.3f} / "
                     f"{s['max']:.3f} | {a['std']:.3f} / {a['p99']:.3f} / {a['max']:.3f} |")
    lines += [
        "",
        "\"Server step\" is the difference of consecutive `timestamp`s the client saw (stamped by the "
        "server's tick); \"arrival step\" the difference of the client's clock when each new one "
        "appeared (polled every 0.1 ms), so it includes the client's own scheduling. \"Ticks not seen\" "
        "counts 2 ms slots without a new timestamp at the client: a late server tick, or two packages "
        "that arrived together (ur_rtde keeps only the newest).",
        "",
        "## servoL at 500 Hz (`initPeriod` / `servoL` / `waitPeriod`)",
        "",
        "| condition | calls | loop rate (Hz) | late periods (> 3 ms) | final error (mm) |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(f"| {r['label']} | {r['servo_calls']} | {r['servo_rate_hz']:.1f} | {r['servo_late']} "
                     f"| {r['servo_final_err_mm']:.3f} |")
    lines += ["", f"Ratio loaded / idle of the servo loop rate: {loaded['servo_rate_hz'] / idle['servo_rate_hz']:.3f}.",
              "",
              "## Server cost per tick (in-process)",
              "",
              f"One tick serving ur_rtde's receive recipe ({len(RECEIVE_DEFAULTS)} variables) and its control "
              f"recipe ({len(CONTROL_OUTPUTS)}): {args.tick_cost_us:.0f} µs, i.e. "
              f"{args.tick_cost_us * 500 / 1e4:.1f} % of one core at 500 Hz (sim-clock twin, packages built and "
              "dropped without sockets; the twin's physics thread is not included).",
              ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=300, help="round trips per condition")
    parser.add_argument("--duration-s", type=float, default=3.0, help="stream / servo duration per condition")
    parser.add_argument("--out", type=Path, default=Path("docs/bench-rtde.md"))
    args = parser.parse_args(argv)
    if args.count < 10 or not 0.5 <= args.duration_s <= 60:
        parser.error("--count must be >= 10 and --duration-s in [0.5, 60]")
    results = [measure("idle", args.count, args.duration_s, load=False),
               measure("one core loaded", args.count, args.duration_s, load=True)]
    args.tick_cost_us = tick_cost_us()
    text = render(results, args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=args.out.parent, delete=False, suffix=".tmp") as tmp:
        tmp.write(text)
    os.replace(tmp.name, args.out)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
