"""``--panel`` for the commands that run episodes: the options and the serving loop.

::

    reconvla-ur5 run --panel                       # http://127.0.0.1:8080, press Start
    reconvla-ur5 run --panel --panel-autostart --episodes 3
    reconvla-ur5 run --panel --panel-host 0.0.0.0 --panel-token "$(cat ~/.panel-token)"
    reconvla-ur5 campaign --spec campaigns/x.toml --out out/x --panel   # Start runs the campaign

The run's own ``--host`` is the UR controller's address, so the panel's bind is
``--panel-host`` (loopback by default). Any other address requires ``--panel-token``: the
command refuses to start, binding nothing, without one. A token given is required on any
bind: browsers without it watch; their commands are refused.
"""

from __future__ import annotations

import argparse
import sys
import time

from reconvla_ur5.access import require_token_for
from reconvla_ur5.stop_signals import StopSignals

# From a signal to the end of the running episode: the loop's next step, then the arm's close
# (bounded by its own deadlines) and the record.
RUN_END_S = 10.0


class RunAborted(RuntimeError):
    """The operator aborted the run on the panel: no further trials."""


def add_panel_arguments(parser: argparse.ArgumentParser, *, labels: bool = True, runs: bool = True) -> None:
    """The panel's options; ``runs`` False: only the bind and token (``record-demos``: no run to start)."""
    g = parser.add_argument_group("operator panel")
    g.add_argument("--panel", action="store_true",
                   help="serve the viser operator panel; " + ("episodes start from it" if runs else
                                                              "it drives the recording beside --teleop's device"))
    g.add_argument("--panel-host", default="127.0.0.1",
                   help="panel bind address (default loopback; anything else requires --panel-token)")
    g.add_argument("--panel-port", type=int, default=8080, help="panel port (0: any free port)")
    g.add_argument("--panel-token", help="operator token (>= 8 characters) that controls need, on any bind; "
                                         "required off loopback")
    if not runs:
        return
    g.add_argument("--panel-autostart", action="store_true", help="start the run at once instead of waiting for Start")
    if labels:
        g.add_argument("--label-trials", action="store_true",
                       help="wait for an outcome label on the panel after each trial (always on with --robot ur5)")
    g.add_argument("--panel-exit", action="store_true", help="exit when the run ends (default: serve until Ctrl-C)")


def check_panel_arguments(args) -> None:
    """Refuse a bad bind before anything is loaded or bound (one-line ``ValueError``)."""
    require_token_for(args.panel_host, args.panel_token)
    if not 0 <= args.panel_port <= 65535:
        raise ValueError(f"--panel-port: expected 0..65535, got {args.panel_port}")


def serve_run(args, cfg, start, command: str = "run") -> int:
    """``run --panel``: serve the panel; each Start calls ``start(cfg, settings, channel, out)``,
    which runs the episodes (``control.episode.run_episodes``) of ``cfg`` with the panel's
    mode and K, and its task, condition, episodes and seed in ``settings``."""
    from reconvla_ur5.control.build import judged_by_operator
    from reconvla_ur5.control.operator import OperatorChannel
    from reconvla_ur5.envs.conditions import condition_names
    from reconvla_ur5.envs.tasks import task_names
    from reconvla_ur5.panel.protocol import Choices, RunSettings
    from reconvla_ur5.panel.server import Panel

    if cfg.loop.on_halt == "abort" and args.on_halt is None:
        cfg = cfg.replace("loop", on_halt="wait")  # with a panel, an SMD halt waits for the operator
    channel = OperatorChannel()
    starts = []

    def start_run(s: RunSettings):
        starts.append(s)
        start(cfg.replace("reliability", mode=s.mode, k=s.k), s, channel,
              args.out if len(starts) == 1 else args.out / f"start-{len(starts)}")

    settings = RunSettings(task=args.task, condition=args.condition, mode=cfg.reliability.mode, k=cfg.reliability.k,
                           episodes=args.episodes, seed=args.seed)
    panel = Panel(channel, settings=settings, choices=Choices(tuple(task_names()), tuple(condition_names())),
                  start_run=start_run, host=args.panel_host, port=args.panel_port, token=args.panel_token,
                  label_trials=args.label_trials or judged_by_operator(cfg))
    return _serve(panel, args, starts, settings, command)


def serve_campaign(args, spec, run_campaign, describe) -> int:
    """``campaign --panel``: Start runs the campaign (``--workers 1``); the panel watches each
    trial, answers its halts and shows its progress. The spec decides the cells, so the run
    settings are not offered; Abort ends the trial and the campaign (resume it with --resume)."""
    from reconvla_ur5.control.operator import OperatorChannel
    from reconvla_ur5.panel.protocol import Choices, RunSettings
    from reconvla_ur5.panel.server import Panel

    channel = OperatorChannel()
    starts = []

    def operator_for(job):
        if channel.run_aborted:
            raise RunAborted("campaign aborted on the panel; continue it with --resume")
        return channel

    def start_run(_settings):
        from reconvla_ur5.control.loop import Interrupted

        starts.append(_settings)
        try:
            rows = run_campaign(spec, args.out, resume=args.resume or len(starts) > 1, workers=1,
                                progress=not args.quiet, operator_factory=operator_for)
        except RunAborted as stopped:  # the store is consistent: no trial had started
            print(stopped, flush=True)
            return
        except Interrupted:  # a signal: _serve says so; the interrupted trial re-runs on --resume
            return
        print(describe(spec, rows), flush=True)

    settings = RunSettings()
    panel = Panel(channel, settings=settings, choices=Choices((settings.task,), (settings.condition,)),
                  start_run=start_run, host=args.panel_host, port=args.panel_port, token=args.panel_token,
                  run_controls=False, title=f"reconvla-ur5 campaign {spec.name}")
    return _serve(panel, args, starts, settings, "campaign")


def _serve(panel, args, starts, settings, command: str) -> int:
    """Serve until ``--panel-exit``'s run ends or SIGINT / SIGTERM. A signal ends the running
    episode through the loop's ending, with its record (``OperatorChannel.interrupt``: the
    loop runs on the panel's thread), and exits 128 + N as ``run`` does without a panel."""
    panel.start()
    print(f"operator panel: {panel.url}" + ("  (controls need the token)" if panel.require_token else ""),
          flush=True)
    ended = True
    try:
        with StopSignals(panel.channel.interrupt) as stop:
            if args.panel_autostart:
                panel.start_run_now(settings)
            while stop.signum is None:
                time.sleep(0.2)
                if args.panel_exit and starts and panel.wait_for_run(0):
                    break
            if stop.signum is not None:
                ended = panel.wait_for_run(RUN_END_S)
    finally:
        panel.stop()
    if stop.signum is not None:
        stopped = "the arm is stopped" if ended else f"the run did not end within {RUN_END_S:g} s"
        print(f"reconvla-ur5 {command}: interrupted by signal {stop.name}; {stopped}", file=sys.stderr)
        return 128 + stop.signum
    if panel.run_error:
        print(f"reconvla-ur5 {command}: {panel.run_error}", file=sys.stderr)
        return 2
    return 0
