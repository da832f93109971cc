"""Benchmark demonstration recording: expert episodes per minute, and where the time goes.

    .venv/bin/python bench/demos.py [--episodes 2] [--out docs/bench-demos.md]

Side by side in one run, on the same seeds of every demonstrated task (standard condition):

1. the expert on the twin without cameras (physics, controller, safety layer, expert);
2. the same with both cameras rendered every decision (what a policy rollout also pays);
3. the full ``record-demos`` path: rendering plus LeRobotDataset v3 writing (video encoding).

The figure the team asked for is (3), "demonstrations recorded per minute". The machine's
load average is printed with the figures: on a shared 2-core box it moves them a lot.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from reconvla_ur5.control.config import load_config  # noqa: E402
from reconvla_ur5.envs.task_env import TaskEnv  # noqa: E402
from reconvla_ur5.envs.demos import record, run_expert_episode  # noqa: E402
from reconvla_ur5.envs.tasks import demonstrated_task_names, load_task  # noqa: E402


def _episodes(env: TaskEnv, tasks, episodes: int, render: bool) -> tuple[float, int]:
    t0, frames = time.perf_counter(), 0
    for task in tasks:
        for seed in range(episodes):
            frames += run_expert_episode(env, task, "standard", seed, render=render)["steps"]
    return time.perf_counter() - t0, frames


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=2, help="episodes per task in each case")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "bench-demos.md")
    args = p.parse_args()
    tasks = [load_task(n) for n in demonstrated_task_names()]
    n = args.episodes * len(tasks)
    load0 = os.getloadavg()[0]
    env = TaskEnv(load_config())
    rows = []
    try:
        for label, render in (("expert on the twin, no cameras", False), ("+ both cameras rendered", True)):
            wall, frames = _episodes(env, tasks, args.episodes, render)
            rows.append((label, wall, frames))
    finally:
        env.close()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = record(load_config(), tasks, "standard", args.episodes, 0, Path(tmp) / "bench", log=lambda m: None)
        rows.append(("+ LeRobotDataset writing (record-demos)", time.perf_counter() - t0, summary["recorded_frames"]))
    load1 = os.getloadavg()[0]

    base = rows[0][1]
    lines = [
        "# Demonstration recording benchmark",
        "",
        f"`.venv/bin/python bench/demos.py --episodes {args.episodes}` — {platform.machine()}, "
        f"{os.cpu_count()} cores, load average {load0:.1f} → {load1:.1f} during the run; "
        f"{n} expert episodes ({args.episodes} per task, seeds 0..{args.episodes - 1}, standard condition) "
        "in each case, all from one run. Cameras: scene + wrist, 128x128 RGB; fps 10.",
        "",
        "| case | wall s | episodes per minute | frames per s | time vs no cameras |",
        "|---|---:|---:|---:|---:|",
    ]
    for label, wall, frames in rows:
        lines.append(f"| {label} | {wall:.1f} | {n / wall * 60:.1f} | {frames / wall:.1f} | {wall / base:.2f} |")
    lines += ["", f"Demonstrations recorded per minute: **{n / rows[-1][1] * 60:.1f}** "
              f"(the last row; the dataset holds successful episodes only).", ""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
