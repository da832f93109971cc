"""``reconvla-ur5 record-demos``: demonstrations as a LeRobotDataset v3 — the twin's scripted
expert (:mod:`reconvla_ur5.envs.demos`), or an operator on an arm (:mod:`reconvla_ur5.teleop`).

::

    reconvla-ur5 record-demos --task all --condition standard --episodes 50 --seed 0 --out DIR
    reconvla-ur5 record-demos --robot ur5 --host 192.168.1.10 --teleop keyboard --task all --out DIR

On an arm (``--robot ur5``): the cell's ``--config`` (default ``configs/ur5.toml``) gives the
cameras, the servo stream, the safety layer and ``[teleop]``; ``--episodes`` stops after that
many saved episodes (default: until the operator quits); ``--resume`` adds to an existing set;
``--panel`` (``--panel-host/--panel-port/--panel-token`` as ``run``'s) serves the recording
panel (:mod:`reconvla_ur5.panel.recording`), which feeds the session beside the device.
Exit codes: 0 done; 2 bad input or nothing to connect to; 3 a robot fault (the open episode is
dropped, every saved one kept); 128 + N stopped by signal N (likewise).
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.conditions import condition_names, load_condition
from reconvla_ur5.envs.demos import ExecutionNoise, record
from reconvla_ur5.envs.tasks import Task, demonstrated_task_names, load_task, task_names
from reconvla_ur5.jobs.with_panel import add_panel_arguments, check_panel_arguments
from reconvla_ur5.stop_signals import StopSignals


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="reconvla-ur5 record-demos",
                                description="Record scripted-expert demonstrations on the twin (LeRobotDataset v3).")
    p.add_argument("--task", required=True, help=f"a task name or 'all' ({', '.join(demonstrated_task_names())})")
    p.add_argument("--robot", choices=("twin", "ur5"), default="twin",
                   help="twin: the scripted expert on the twin; ur5: an operator on an arm (or the twin-server)")
    p.add_argument("--condition", default="standard", help=f"one of {', '.join(condition_names())} (twin)")
    p.add_argument("--episodes", type=int,
                   help="twin: episodes attempted per task (seeds S .. S+N-1; required); ur5: stop after N saved")
    p.add_argument("--seed", type=int, default=0, help="first seed S")
    p.add_argument("--out", type=Path, required=True, help="output folder (the dataset root); must not exist")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output of this command (twin)")
    arm = p.add_argument_group("on an arm (--robot ur5)")
    arm.add_argument("--host", help="the UR controller's address (default: the config's [robot] host)")
    arm.add_argument("--config", type=Path, help="the cell's configuration (default configs/ur5.toml)")
    arm.add_argument("--teleop", choices=("keyboard", "spacemouse", "freedrive"), default="keyboard",
                     help="keyboard / spacemouse: drive the TCP; freedrive: move the arm by hand (teach mode)")
    arm.add_argument("--resume", action="store_true", help="add episodes to an existing set recorded on an arm")
    add_panel_arguments(p, runs=False)
    d = ExecutionNoise()
    p.add_argument("--noise-pos-m", type=float, default=d.pos_std_m,
                   help="DART: std of the executed target's position offset at full level (m; 0 = none)")
    p.add_argument("--noise-yaw-rad", type=float, default=d.yaw_std_rad,
                   help="DART: std of the executed target's yaw offset at full level (rad; 0 = none)")
    p.add_argument("--noise-correlation", type=float, default=d.correlation,
                   help="AR(1) coefficient of the offsets from one decision to the next")
    p.add_argument("--start-jitter-rad", type=float, default=d.start_jitter_rad,
                   help="perturb the start pose's joints by up to this much (rad; 0 = home)")
    p.add_argument("--slip-fraction", type=float, default=d.slip_fraction,
                   help="share of episodes whose first grasp is made to slip, so the re-grasp is recorded")
    return p.parse_args(argv)


def noise_of(args: argparse.Namespace) -> ExecutionNoise:
    return ExecutionNoise(pos_std_m=args.noise_pos_m, yaw_std_rad=args.noise_yaw_rad,
                          correlation=args.noise_correlation, start_jitter_rad=args.start_jitter_rad,
                          slip_fraction=args.slip_fraction)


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
    if args.robot == "twin" and args.episodes is None:
        raise ValueError("--episodes: required on the twin (episodes per task)")
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes: expected a positive integer, got {args.episodes}")
    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    try:
        noise_of(args)
    except ValueError as e:
        raise ValueError(f"--noise-*/--start-jitter-rad: {e}") from None
    if args.panel:
        if args.robot != "ur5":
            raise ValueError("--panel: the recording panel drives an operator's session (--robot ur5)")
        check_panel_arguments(args)   # a bad bind is refused before anything connects or binds
    out: Path = args.out
    if args.robot == "ur5":
        return tasks   # the arm's set checks its own folder (teleop.episode_store)
    if out.exists():
        if not args.overwrite:
            raise ValueError(f"--out: {out} exists; pass --overwrite to replace it")
        if not (out / "summary.json").is_file():
            raise ValueError(f"--out: {out} exists and is not an output of record-demos (no summary.json); "
                             "refusing to replace it")
    return tasks


def main(argv: list[str]) -> int:
    args = _parse(argv)
    try:
        tasks = _check_args(args)
    except ValueError as e:
        print(f"record-demos: {e}", file=sys.stderr)
        return 2
    command = "reconvla-ur5 record-demos " + " ".join(argv)
    if args.robot == "ur5":
        return _record_on_arm(args, tasks, command)
    summary = record(load_config(), tasks, args.condition, args.episodes, args.seed, args.out, command=command,
                     log=lambda m: print(m, file=sys.stderr, flush=True), noise=noise_of(args))
    for name, t in summary["tasks"].items():
        print(f"{name}: {t['succeeded']}/{t['attempted']} succeeded ({100 * t['success_rate']:.0f}%), {t['wall_s']} s")
    print(f"{summary['recorded_episodes']} episodes ({summary['recorded_frames']} frames) in {args.out}, "
          f"{summary['wall_s']} s ({summary['episodes_per_minute']} episodes/min)")
    if summary["recorded_episodes"] == 0:
        print("record-demos: no episode succeeded; the dataset is empty", file=sys.stderr)
        return 1
    return 0


def _record_on_arm(args: argparse.Namespace, tasks: list[Task], command: str) -> int:
    from reconvla_ur5.control.build import open_ur5
    from reconvla_ur5.files import REPO_ROOT
    from reconvla_ur5.panel.recording import RecordingPanel
    from reconvla_ur5.policy.dataset import FPS
    from reconvla_ur5.robot.arm import RobotFault, make_arm
    from reconvla_ur5.teleop.devices import KEY_HELP, KeyboardDevice, SpaceMouseDevice
    from reconvla_ur5.teleop.episode_store import EpisodeStore
    from reconvla_ur5.teleop.session import RecordingSession

    raw_tty = args.teleop != "spacemouse" and sys.stdin.isatty()
    end = "\r\n" if raw_tty else "\n"   # a terminal in raw mode does not return the carriage itself

    def log(message: str) -> None:
        sys.stderr.write(message + end)
        sys.stderr.flush()

    try:
        cfg = load_config(args.config or REPO_ROOT / "configs" / "ur5.toml")
        if cfg.robot.kind != "ur5":
            raise ValueError(f"{cfg.source}: [robot] kind is {cfg.robot.kind!r}; --robot ur5 needs a ur5 cell's config")
        if args.host:
            cfg = cfg.replace("robot", host=args.host)
        if abs(cfg.loop.decision_dt_s * FPS - 1.0) > 1e-9:  # the session paces at the cell's rate
            raise ValueError(f"{cfg.source}: [loop] decision_dt_s is {cfg.loop.decision_dt_s:g} s; a "
                             f"demonstration set is recorded at {FPS} fps (decision_dt_s = {1 / FPS:g})")
        store = EpisodeStore.open(args.out, resume=args.resume, command=command)
        backend, cameras = open_ur5(cfg)
    except (ValueError, OSError) as err:   # OSError: unreachable controller or camera, unreadable file
        print(f"record-demos: {err}", file=sys.stderr)
        return 2
    arm = make_arm(cfg, backend)
    device = None

    def interrupt(signum: int) -> None:
        if session is not None:
            session.interrupt(f"signal {signal.Signals(signum).name}")

    session = panel = None
    with StopSignals(interrupt) as stop:  # the handlers restored after the clean-up below
        try:
            try:
                # The keys ("w/s ±x ...") and the device come last: a terminal in raw mode shows no Ctrl-C.
                device = SpaceMouseDevice(cfg.teleop) if args.teleop == "spacemouse" else KeyboardDevice(cfg.teleop)
            except ConnectionError as err:
                print(f"record-demos: {err}", file=sys.stderr)
                return 2
            session = RecordingSession(arm, cameras, store, tasks, device,
                                       mode="freedrive" if args.teleop == "freedrive" else "teleop", teleop=cfg.teleop,
                                       decision_dt_s=cfg.loop.decision_dt_s, max_frame_age_s=cfg.loop.max_frame_age_s,
                                       max_episodes=args.episodes, log=log)
            log(f"record-demos: {cfg.robot.host}, {args.teleop}; {KEY_HELP if args.teleop != 'spacemouse' else ''}")
            log(f"record-demos: {len(store.episodes)} episodes in {args.out}")
            if args.panel:
                try:
                    panel = RecordingPanel(session, host=args.panel_host, port=args.panel_port,
                                           token=args.panel_token).start()
                except RuntimeError as err:   # the port taken, the page process dead
                    print(f"record-demos: {err}", file=sys.stderr)
                    return 2
                log(f"record-demos: recording panel {panel.url}" + ("  (controls need the token)"
                                                                    if panel.require_token else ""))
            if stop.signum is not None:  # came before the session was there to hear it
                interrupt(stop.signum)
            try:
                why = session.run()
            except RobotFault as err:
                why, rc = f"robot fault: {err}", 3
            else:
                rc = 128 + stop.signum if stop.signum is not None else 0
        finally:
            if panel is not None:
                panel.stop()
            if device is not None:
                device.close()
            problem = arm.close()
            if problem:
                log(f"record-demos: {problem}")
            for cam in cameras.values():
                cam.stop()
            backend.disconnect()
            if store.saving:
                log(f"record-demos: waiting for {store.saving} episode(s) being saved")
            failed = store.close()
    status = session.status()
    log(f"record-demos: {why}; {len(store.episodes)} episodes in {args.out} ({status.saved_this_session - len(failed)} "
        f"saved now, {status.discarded} dropped{f', {len(failed)} FAILED to save' if failed else ''})")
    return rc if not failed or rc else 1
