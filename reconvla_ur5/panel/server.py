"""The operator panel, robot side: serves the page from its own process and acts on its commands.

::

    panel = Panel(channel, settings=RunSettings(task="wipes_near_red_cup"), start_run=runner)
    panel.start()          # serves http://127.0.0.1:8080 ; panel.url
    ...
    panel.stop()

The viser server, its browsers and every conversion for them run in the page process
(:mod:`reconvla_ur5.panel.page`), so neither a browser nor the web server shares the loop's
interpreter lock. In this process two panel threads do the hand-over: one sends a
:class:`~reconvla_ur5.panel.protocol.Snapshot` at ``update_hz`` (what the loop left in a
:class:`~reconvla_ur5.panel.feed.PanelFeed`, the robot's safety state, the trial), the other
receives the operator's commands and acts on them through the
:class:`~reconvla_ur5.control.operator.OperatorChannel` — a halt stops the servo stream at
once; everything else the loop takes at its next step. The robot is reached only through the
announced :class:`~reconvla_ur5.control.operator.TrialView`: the arm's own API
(``Arm.status``, ``Arm.unlock_protective_stop``) and the twin's scene.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
from collections import deque
from typing import Callable

from reconvla_ur5.control.config import MAX_K
from reconvla_ur5.control.operator import LoopStatus, OperatorChannel, Request, Trial, TrialView
from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel.feed import PanelFeed
from reconvla_ur5.panel.page import HEAVY_PERIOD_S, run_page
from reconvla_ur5.panel.protocol import Choices, RunSettings
from reconvla_ur5.panel.twin_scene import twin_scene
from reconvla_ur5.robot.ur5 import UNLOCK_DELAY_S
from reconvla_ur5.access import require_token_for

log = logging.getLogger(__name__)

PAGE_START_TIMEOUT_S = 120.0  # a fresh interpreter importing viser on a loaded 2-core machine


class Panel:
    """The operator panel over one :class:`OperatorChannel`.

    ``start_run(settings)`` runs the episodes a Start asks for (on a worker thread; it
    returns when they are done), after :func:`check_settings`. ``host``/``port``: the page's
    bind (loopback by default; any other address needs ``token``; port 0 takes a free one).
    A ``token`` given is required for controls whatever the bind; ``require_token`` False
    waives it on loopback. ``label_trials`` makes ``run`` wait for an outcome label
    after each trial (real arm). ``run_controls`` False hides task/condition/mode/K/episodes/
    seed (a campaign's spec sets them). ``refusals`` lists ``(action, why)`` of every refused
    or failed command, newest last.
    """

    def __init__(self, channel: OperatorChannel, *, settings: RunSettings = RunSettings(),
                 choices: Choices | None = None, start_run: Callable[[RunSettings], object] | None = None,
                 host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
                 require_token: bool | None = None, label_trials: bool = False, update_hz: float = 5.0,
                 run_controls: bool = True, title: str = "reconvla-ur5 operator panel"):
        if require_token is None and token is not None:
            # An operator who set a token means it: on loopback too, or any local process
            # could command the arm (the policy server also requires a token it was given).
            require_token = True
        self.require_token = require_token_for(host, token, require_token)  # refuses before binding
        self.choices = choices or Choices((settings.task,), (settings.condition,))
        check_settings(settings, self.choices)
        if not update_hz > 0:
            raise ValueError(f"panel update_hz: expected a positive rate, got {update_hz!r}")
        self.channel, self.host = channel, host
        self.options = p.PageOptions(host=host, port=port, token=token, require_token=self.require_token,
                                     settings=settings, choices=self.choices, run_controls=run_controls,
                                     title=title, max_k=MAX_K)
        self.start_run, self.label_trials, self.update_hz = start_run, label_trials, update_hz
        channel.label_trials = label_trials
        self.feed = PanelFeed(channel)
        self.refusals: list[tuple[str, str]] = []
        self.run_error: str | None = None
        self.client_count = 0
        self.port: int | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._worker: threading.Thread | None = None
        self._process = None
        self._snapshots = self._commands = None
        self._replies: deque = deque()  # (client_id, title, text, colour), for the next snapshot
        self._cleared = False
        self._sent = {"version": 0, "decision": 0, "decision_at": 0.0, "scene": None}
        self._protective_since: float | None = None

    # ------------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> "Panel":
        """Start the page process, wait until it serves, start the hand-over threads."""
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no torch, no loop threads
        snapshots_read, self._snapshots = ctx.Pipe(duplex=False)
        self._commands, commands_write = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=run_page, args=(self.options, snapshots_read, commands_write),
                                    name="reconvla-panel-page", daemon=True)
        self._process.start()
        snapshots_read.close()
        commands_write.close()
        try:
            first = self._commands.recv() if self._commands.poll(PAGE_START_TIMEOUT_S) else None
        except EOFError:  # it died before serving (its traceback is on stderr)
            first = p.Command(0, p.FAILED, {"error": f"the page process exited ({self._process.exitcode})"})
        if first is None:
            self._end_page()
            raise RuntimeError(f"panel: the page process did not start within {PAGE_START_TIMEOUT_S:.0f} s")
        if first.action != p.READY:
            self._end_page()
            raise RuntimeError(f"panel: the page could not serve on {self.host}:{self.options.port}: "
                               f"{first.payload.get('error')}")
        self.port = first.payload["port"]
        for target, name in ((self._send_loop, "panel-snapshots"), (self._command_loop, "panel-commands")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self) -> None:
        """Close the channel (a waiting loop aborts, a label wait ends), stop serving."""
        self.channel.close()
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._end_page()

    def _end_page(self) -> None:
        if self._snapshots is not None:
            self._snapshots.close()  # the page process ends at its next read
        if self._process is not None:
            self._process.join(timeout=10.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=5.0)
        if self._commands is not None:
            self._commands.close()

    def wait_for_run(self, timeout_s: float | None = None) -> bool:
        """Block until the run a Start began has finished; False on timeout."""
        if self._worker is not None:
            self._worker.join(timeout_s)
            return not self._worker.is_alive()
        return True

    def start_run_now(self, settings: RunSettings) -> None:
        """Start ``settings`` on a worker thread (what the Start button does)."""
        if self.start_run is None:
            raise RuntimeError("this panel cannot start runs")
        if self._worker is not None and self._worker.is_alive():
            raise RuntimeError("a run is in progress; abort it first")
        self.channel.run_aborted = False
        self.run_error = None
        self.feed.clear()
        self._cleared = True

        def work():
            try:
                self.start_run(settings)
            except Exception as err:  # shown on the panel; the run has ended safely (run_episode's finally)
                self.run_error = f"{type(err).__name__}: {err}"
                log.exception("panel: run failed")

        self._worker = threading.Thread(target=work, name="panel-run", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ commands
    def _command_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if not self._commands.poll(0.2):
                    continue
                cmd = self._commands.recv()
            except (EOFError, OSError):  # the page process ended
                if not self._stop.is_set():
                    log.error("panel: the page process ended; the loop runs on without a panel")
                return
            self._handle(cmd)

    def _handle(self, cmd: p.Command) -> None:
        if cmd.action == p.CLIENTS:
            self.client_count = cmd.payload["count"]
            return
        if cmd.action == p.REFUSED:
            self.refusals.append((cmd.payload["action"], cmd.payload["why"]))
            log.warning("panel: refused %s from client %s: no valid token", cmd.payload["action"], cmd.client_id)
            return
        try:
            title, text = self._act(cmd)
        except Exception as err:  # an operator mistake must not take the panel down
            self.refusals.append((cmd.action, str(err)))
            self._replies.append((cmd.client_id, f"{cmd.action} failed", str(err), "red"))
            return
        self._replies.append((cmd.client_id, title, text, "green"))

    def _act(self, cmd: p.Command) -> tuple[str, str]:
        """Carry out one operator action; returns the notification, raises to refuse."""
        ch, what = self.channel, cmd.action
        if what in (p.HALT, p.PAUSE):
            if ch.status != LoopStatus.RUNNING:
                raise RuntimeError(f"nothing to {what}: the loop is {ch.status}")
            ch.request(Request(what))
            return what.capitalize(), "sent; the loop stops before its next motion command"
        if what == p.ABORT:
            ch.abort_run()
            return "Abort", "the episode ends and no further episodes start"
        if what == p.RESUME:
            if ch.status != LoopStatus.HALTED:
                raise RuntimeError(f"nothing to resume: the loop is {ch.status}")
            if ch.resume_needs_confirmation and not cmd.payload.get("confirmed"):
                raise RuntimeError(f"resuming after '{ch.halt_reason}' needs the confirmation")
            ch.resume()
            return "Resumed", f"after {ch.halt_reason}"
        if what == p.START:
            settings = cmd.payload["settings"]
            check_settings(settings, self.choices)
            self.start_run_now(settings)
            return "Started", f"{settings.task} / {settings.condition} / {settings.mode} (K={settings.k})"
        if what == p.UNLOCK:
            self._unlock()
            return "Protective stop unlocked", "the robot may be started again"
        if what == p.LABEL:
            view = ch.trial_view
            if view is None:
                raise RuntimeError("no trial to label yet")
            if not self.label_trials:
                raise RuntimeError("this run does not take outcome labels (real-arm trials do; --label-trials)")
            name = view.trial.name
            if cmd.payload["trial"] != name:
                raise RuntimeError(f"the page showed trial {cmd.payload['trial']}, the loop is at {name}")
            ch.label(name, cmd.payload["success"], cmd.payload["note"])
            return "Label saved", f"{name}: {'success' if cmd.payload['success'] else 'failure'}"
        raise ValueError(f"unknown panel action {what!r}; valid: {', '.join(p.ACTIONS)}")

    def _unlock(self) -> None:
        view = self.channel.trial_view
        if view is None:
            raise RuntimeError("no robot connected yet")
        allowed, why = self._unlock_allowed(view.arm.status().protective_stopped)
        if not allowed:
            raise RuntimeError(why)
        view.arm.unlock_protective_stop()
        self._protective_since = None

    def _unlock_allowed(self, protective: bool) -> tuple[bool, str]:
        if not protective:
            return False, "the robot is not protective-stopped"
        if self.channel.status in (LoopStatus.RUNNING, LoopStatus.HALTED):
            return False, "the loop is still running"
        waited = time.monotonic() - (self._protective_since or time.monotonic())
        if waited < UNLOCK_DELAY_S:
            return False, f"UR allows an unlock {UNLOCK_DELAY_S:.0f} s after the stop ({waited:.1f} s so far)"
        return True, ""

    # ------------------------------------------------------------------ snapshots
    def _send_loop(self) -> None:
        period_s = 1.0 / self.update_hz
        while not self._stop.wait(period_s):
            try:
                snap = self._snapshot()
            except Exception:  # keep serving; the loop does not depend on this thread
                log.exception("panel: snapshot failed")
                continue
            try:
                self._snapshots.send(snap)  # blocks only this thread when the page lags
            except (OSError, EOFError, ValueError):  # the page process ended (or stop() closed the pipe)
                return

    def _snapshot(self) -> p.Snapshot:
        ch, view = self.channel, self.channel.trial_view  # one read: this trial's arm and scene
        records, self._sent["version"] = self.feed.since(self._sent["version"])
        snap = p.Snapshot(records=records, loop=str(ch.status), halt_reason=ch.halt_reason,
                            resume_needs_confirmation=ch.resume_needs_confirmation, run_error=self.run_error)
        snap.cleared, self._cleared = self._cleared, False
        now = time.monotonic()
        if (self.feed.decision_version != self._sent["decision"]
                and now - self._sent["decision_at"] >= HEAVY_PERIOD_S):
            self._sent["decision"], self._sent["decision_at"] = self.feed.decision_version, now
            snap.decision = self.feed.decision
        snap.robot = self._robot_status(view)
        snap.unlock = self._unlock_allowed(bool(snap.robot.get("protective")))
        scene = view.scene if view is not None else None
        if scene is not None:
            snap.twin_id = id(scene)
            if scene is not self._sent["scene"]:
                snap.twin = twin_scene(scene)
            snap.objects = {name: scene.object_pose(name) for name in scene.object_names}
        self._sent["scene"] = scene
        if view is not None:
            t = view.trial
            snap.trial = {"index": t.index, "total": t.total, "name": t.name, "task": t.task,
                          "condition": t.condition, "mode": t.mode, "k": t.k, "seed": t.seed,
                          "next_setup": self._next_setup(t, scene is not None)}
        while self._replies:
            snap.replies.append(self._replies.popleft())
        return snap

    def _robot_status(self, view: TrialView | None) -> dict:
        """The arm's status for the page (``{}`` before any trial), and when its protective
        stop began (for UR's unlock delay)."""
        if view is None:
            return {}
        try:
            status = view.arm.status()
        except Exception as err:  # a disconnected backend: show that, keep going
            return {"robot_error": str(err)}
        if status.protective_stopped:
            self._protective_since = self._protective_since or time.monotonic()
        else:
            self._protective_since = None
        return {"robot_mode": status.robot_mode, "safety_mode": status.safety_mode,
                "protective": status.protective_stopped}

    @staticmethod
    def _next_setup(trial: Trial, on_twin: bool) -> str | None:
        """How the next trial's scene is set up: by the twin itself, or by the operator on a
        real cell from the task's seeded layout; ``None`` after the last trial."""
        if trial.index + 1 >= trial.total:
            return None
        return "the twin lays out the next scene itself" if on_twin else setup_instruction(trial.task, trial.seed + 1)


def check_settings(s: RunSettings, choices: Choices) -> None:
    """Refuse settings no control offers, naming the first wrong one (``ValueError``): viser
    bounds its widgets in the browser only, so a client can send anything."""
    for name, value, options in (("task", s.task, choices.tasks), ("condition", s.condition, choices.conditions),
                                 ("mode", s.mode, choices.modes)):
        if value not in options:
            raise ValueError(f"{name}: expected one of {list(options)}, got {value!r}")
    for name, value, low, high in (("K", s.k, 1, MAX_K), ("episodes", s.episodes, 1, p.MAX_EPISODES),
                                   ("seed", s.seed, 0, p.MAX_SEED)):
        if not (isinstance(value, int) and not isinstance(value, bool) and low <= value <= high):
            raise ValueError(f"{name}: expected an integer in {low}..{high}, got {value!r}")


def setup_instruction(task_name: str, seed: int) -> str:
    """Where to place each object for the trial with ``seed`` (the task's seeded layout,
    base frame; yaw about z), for a person setting up a real cell."""
    import numpy as np

    from reconvla_ur5.envs.tasks import load_task, sample_layout

    layout = sample_layout(load_task(task_name), seed)
    return "; ".join(f"{name} at x={x:.3f} m, y={y:.3f} m, yaw={np.degrees(yaw):.0f}°"
                     for name, (x, y, yaw) in layout.items())
