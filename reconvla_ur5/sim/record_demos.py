"""``reconvla-ur5 record-demos``: scripted-expert demonstrations on the twin as a LeRobotDataset v3.

::

    reconvla-ur5 record-demos --task all --condition standard --episodes 50 --seed 0 --out DIR

Episode ``i`` of every task runs with seed ``S + i`` (the task's layout and the condition's
draw come from that seed, ``tasks.sample_layout`` / ``conditions.draw_condition``), so a set
is reproducible from its command line. Each decision records both camera frames, the 8-D
state and the 7-D action the expert sent (``episode.TaskEnv``: the control loop's path);
frames are 128x128 RGB at fps = 10.

Failures are **not** written to the dataset: an episode enters it only when the expert
finished and the task's success predicate holds, so the training set holds successes only.
Every episode, recorded or not, is listed in ``summary.json`` with its verdict and reason
(``recorded`` says which; ``dataset_episode_index`` links a recorded one to the dataset).

Output: ``DIR`` is the dataset root (``meta/``, ``data/``, ``videos/``; load it with
``LeRobotDataset("local/<DIR name>", root=DIR, video_backend="pyav")``) plus
``DIR/summary.json``. Everything is written under ``DIR.partial`` and renamed to ``DIR`` at
the end, so ``DIR`` is never half-written; ``summary.json`` there is rewritten atomically
after every episode to show progress.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first mujoco import

from reconvla_ur5.files import write_json_atomic  # noqa: E402
from reconvla_ur5.policy.dataset import scheduling_kept  # noqa: E402
from reconvla_ur5.robot.arm import RobotFault  # noqa: E402
from reconvla_ur5.robot.state import ACTION_DIM, STATE_DIM, action_from_target  # noqa: E402
from reconvla_ur5.sim.conditions import condition_names, load_condition  # noqa: E402
from reconvla_ur5.sim.episode import CAMERAS, TaskEnv  # noqa: E402
from reconvla_ur5.sim.expert import ScriptedExpert  # noqa: E402
from reconvla_ur5.sim.tasks import Task, demonstrated_task_names, load_task, task_names  # noqa: E402

FPS = 10
ROBOT_TYPE = "ur5"
STATE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw", "grip"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "grip"]


def dataset_features(image_size=(128, 128)) -> dict:
    """The LeRobotDataset v3 features of the sim cell (team brief: names, shapes, dtypes)."""
    h, w = image_size
    video = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    return {
        **{f"observation.images.{c}": dict(video) for c in CAMERAS},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ACTION_NAMES},
    }


def run_expert_episode(env: TaskEnv, task: Task, condition: str, seed: int, render: bool = True) -> dict:
    """One expert episode. Returns ``frames`` (list of dicts for ``add_frame``, without
    ``task``) and the verdict: ``success``, ``reason``, ``steps``, ``protective_stop``, ..."""
    obs = env.reset(task, condition, seed, render=render)
    expert = ScriptedExpert(task)
    expert.reset(env.privileged_state(obs.robot))
    frames, fault, clamped = [], None, 0
    for _ in range(task.max_steps):
        target, grip = expert.act(env.privileged_state(obs.robot))
        action = action_from_target(obs.robot.tcp_pose_base, target, grip)
        frame = {"observation.state": obs.state, "action": action}
        frame.update({f"observation.images.{c}": img for c, img in obs.images.items()})
        frames.append(frame)
        try:
            obs = env.step(action, obs.robot, render=render)
        except RobotFault as err:
            fault = err
            break
        clamped += bool(env.sent.verdict is not None and env.sent.verdict.clamped)
        if expert.done:
            break
    outcome = env.outcome()
    if fault is not None:
        reason = f"robot fault: {fault.reason}"
    elif not expert.done:
        reason = f"expert not done after {task.max_steps} steps (phase {expert.phase})"
    else:
        reason = outcome.reason
    success = fault is None and expert.done and outcome.success
    metrics = {k: round(float(v), 5) for k, v in outcome.metrics.items() if not k.startswith("tilt_deg.")}
    return {"frames": frames, "success": bool(success), "reason": "" if success else reason,
            "steps": len(frames), "protective_stop": bool(fault is not None and fault.protective_stop),
            "clamped_steps": clamped, "regrasps": expert.regrasps, "metrics": metrics}


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="reconvla-ur5 record-demos",
                                description="Record scripted-expert demonstrations on the twin (LeRobotDataset v3).")
    p.add_argument("--task", required=True, help=f"a task name or 'all' ({', '.join(demonstrated_task_names())})")
    p.add_argument("--condition", default="standard", help=f"one of {', '.join(condition_names())}")
    p.add_argument("--episodes", type=int, required=True, help="episodes attempted per task (seeds S .. S+N-1)")
    p.add_argument("--seed", type=int, default=0, help="first seed S")
    p.add_argument("--out", type=Path, required=True, help="output folder (the dataset root); must not exist")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output of this command")
    return p.parse_args(argv)


def _check_args(args: argparse.Namespace) -> list[Task]:
    if args.task == "all":
        tasks = [load_task(n) for n in demonstrated_task_names()]
    else:
        if args.task not in task_names():
            raise ValueError(f"--task: unknown task {args.task!r}; valid: all, {', '.join(task_names())}")
        tasks = [load_task(args.task)]
        if not tasks[0].demonstrate:
            raise ValueError(f"--task: {args.task!r} has no expert (demonstrate = false in {tasks[0].path}); "
                             f"demonstrable: {', '.join(demonstrated_task_names())}")
    try:
        load_condition(args.condition)
    except ValueError as e:
        raise ValueError(f"--condition: {e}") from None
    if args.episodes < 1:
        raise ValueError(f"--episodes: expected a positive integer, got {args.episodes}")
    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    out: Path = args.out
    if out.exists():
        if not args.overwrite:
            raise ValueError(f"--out: {out} exists; pass --overwrite to replace it")
        if not (out / "summary.json").is_file():
            raise ValueError(f"--out: {out} exists and is not an output of record-demos (no summary.json); "
                             "refusing to replace it")
    return tasks


def record(tasks: list[Task], condition: str, episodes: int, seed: int, out: Path,
           command: str = "", log=print) -> dict:
    """Record ``episodes`` expert episodes per task into the dataset ``out``; returns the summary."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = out.resolve()
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)   # a previous run of this command that did not finish
    env = TaskEnv()
    dataset = LeRobotDataset.create(repo_id=f"local/{out.name}", fps=FPS, root=partial, robot_type=ROBOT_TYPE,
                                    use_videos=True, video_backend="pyav",
                                    features=dataset_features(env.options.image_size))
    summary = {"command": command, "condition": condition, "first_seed": seed, "episodes_per_task": episodes,
               "fps": FPS, "failure_policy": "failed episodes are not written to the dataset; "
                                             "they are listed here with recorded = false",
               "tasks": {}, "episodes": []}
    t_start = time.perf_counter()
    n_recorded = 0
    try:
        for task in tasks:
            t_task = time.perf_counter()
            for i in range(episodes):
                t_ep = time.perf_counter()
                ep = run_expert_episode(env, task, condition, seed + i)
                frames = ep.pop("frames")
                ep_index = None
                if ep["success"]:
                    for frame in frames:
                        dataset.add_frame({**frame, "task": task.instruction})
                    with scheduling_kept():
                        dataset.save_episode()
                    ep_index, n_recorded = n_recorded, n_recorded + 1
                record_ = {"task": task.name, "instruction": task.instruction, "condition": condition,
                           "mode": "expert", "seed": seed + i, "success": ep["success"], "halted_by_smd": False,
                           "recorded": ep_index is not None, "dataset_episode_index": ep_index,
                           "wall_s": round(time.perf_counter() - t_ep, 3), **ep, "scores": {}}
                summary["episodes"].append(record_)
                log(f"record-demos: {task.name} seed {seed + i}: "
                    f"{'success' if ep['success'] else 'FAILED (' + ep['reason'] + ')'} in {ep['steps']} steps, "
                    f"{record_['wall_s']:.1f} s")
                done = [e for e in summary["episodes"] if e["task"] == task.name]
                wall = time.perf_counter() - t_task
                summary["tasks"][task.name] = {
                    "attempted": len(done), "succeeded": sum(e["success"] for e in done),
                    "success_rate": sum(e["success"] for e in done) / len(done), "wall_s": round(wall, 1)}
                summary["recorded_episodes"] = n_recorded
                summary["recorded_frames"] = sum(e["steps"] for e in summary["episodes"] if e["recorded"])
                summary["wall_s"] = round(time.perf_counter() - t_start, 1)
                summary["episodes_per_minute"] = round(len(summary["episodes"]) / summary["wall_s"] * 60, 2)
                write_json_atomic(partial / "summary.json", summary)
    finally:
        env.close()
        with scheduling_kept():
            dataset.finalize()
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return summary


def main(argv: list[str]) -> int:
    args = _parse(argv)
    try:
        tasks = _check_args(args)
    except ValueError as e:
        print(f"record-demos: {e}", file=sys.stderr)
        return 2
    command = "reconvla-ur5 record-demos " + " ".join(argv)
    summary = record(tasks, args.condition, args.episodes, args.seed, args.out, command=command,
                     log=lambda m: print(m, file=sys.stderr, flush=True))
    for name, t in summary["tasks"].items():
        print(f"{name}: {t['succeeded']}/{t['attempted']} succeeded ({100 * t['success_rate']:.0f}%), {t['wall_s']} s")
    print(f"{summary['recorded_episodes']} episodes ({summary['recorded_frames']} frames) in {args.out}, "
          f"{summary['wall_s']} s ({summary['episodes_per_minute']} episodes/min)")
    if summary["recorded_episodes"] == 0:
        print("record-demos: no episode succeeded; the dataset is empty", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
