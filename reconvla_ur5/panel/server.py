"""The operator panel: a viser server that shows the loop live and sends the operator's commands.

::

    panel = Panel(channel, settings=RunSettings(task="wipes_near_red_cup"), start_run=runner)
    panel.start()          # serves http://127.0.0.1:8080 ; panel.url
    ...
    panel.stop()

What it shows (server-wide, every browser sees the same): the UR5 from its URDF with the TCP
frame, in twin mode the table and the objects; the K candidate chunks of the last decision
as TCP polylines coloured by CQR bound (green low → red high), the chosen one thick and
blue; both camera frames; plots of SMD with its threshold, the chosen/min/max CQR bound and
the decision period; the zone, robot mode, safety mode and protective-stop state; the trial
in progress. Each browser gets its own controls (task, condition, mode, K, start, pause,
halt, resume with confirmation, abort, protective-stop unlock, outcome label) and, when the
panel needs it, its own token field: a client without the token watches, its commands are
refused.

Commands only reach the loop through :class:`~reconvla_ur5.control.operator.OperatorChannel`
requests, which the loop takes once per step; the panel reads the loop through a
:class:`~reconvla_ur5.panel.feed.PanelFeed` on its own thread at ``update_hz``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from reconvla_ur5.control.operator import HALT, PAUSE, OperatorChannel
from reconvla_ur5.panel.feed import PanelFeed, candidate_paths
from reconvla_ur5.panel.security import require_token_for, token_matches
from reconvla_ur5.robot import interface as ur

log = logging.getLogger(__name__)

# UR's rule: a protective stop may be unlocked from the dashboard 5 s after it occurred.
UNLOCK_DELAY_S = 5.0
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
# Plots, candidates and camera frames (the bulk of what goes to browsers) at most every 0.5 s:
# less work on the panel's and viser's threads, so less contention with the loop in this process.
HEAVY_PERIOD_S = 0.5
ZONE_COLOURS = {"safe": "#2f9e44", "warning": "#f08c00", "failure": "#e03131"}
CHOSEN_RGB = (30, 120, 255)
OBJECT_MOVE_M, OBJECT_TURN = 5e-4, 2e-3  # smallest object move (m, quaternion component) sent to browsers
CAMERAS = ("scene", "wrist")
BASE_LINK_WXYZ = (0.0, 0.0, 0.0, 1.0)  # URDF base_link is UR's Base turned by π about z (sim/constants.py)


@dataclass(frozen=True)
class RunSettings:
    """What a Start runs: task, shift condition, selection mode, K, episodes, first seed."""

    task: str = "wipes_near_red_cup"
    condition: str = "standard"
    mode: str = "cqr"
    k: int = 10
    episodes: int = 1
    seed: int = 0


@dataclass(frozen=True)
class Choices:
    """The options the controls offer."""

    tasks: tuple[str, ...]
    conditions: tuple[str, ...]
    modes: tuple[str, ...] = ("default", "random", "mean", "cqr")


def _wxyz(rotvec) -> np.ndarray:
    x, y, z, w = Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_quat()
    return np.array([w, x, y, z])


def bound_colours(bounds: np.ndarray | None, k: int) -> np.ndarray:
    """One RGB (0..255) per candidate: green at the lowest finite bound, red at the highest,
    grey where the bound is missing or not finite."""
    out = np.tile(np.array([150, 150, 150], dtype=float), (k, 1))
    if bounds is None:
        return out
    b = np.asarray(bounds, dtype=float)
    fin = np.isfinite(b)
    if not fin.any():
        return out
    lo, hi = b[fin].min(), b[fin].max()
    c = np.where(fin, (b - lo) / (hi - lo) if hi > lo else 0.0, 0.0)
    out[fin] = np.stack([40 + 215 * c, 200 - 170 * c, 40 + 0 * c], axis=1)[fin]
    return out


class _ClientControls:
    """One browser's control widgets (client-scoped, so each has its own token)."""

    def __init__(self, panel: "Panel", client):
        self.client = client
        gui = client.gui
        s, ch = panel.settings, panel.choices
        with panel._controls_folder:
            self.token = gui.add_text("Token", initial_value="", visible=panel.require_token,
                                      hint="operator token: without it this browser can watch but not control")
            self.halt = gui.add_button("Halt", color="red", hint="stop motion now (servoStop)")
            self.pause = gui.add_button("Pause", color="yellow", hint="stop at the next step and wait for Resume")
            self.resume = gui.add_button("Resume", color="blue", hint="continue after a halt (asks to confirm)")
            self.abort = gui.add_button("Abort", color="gray", hint="end the episode and the run")
            self.unlock = gui.add_button("Unlock protective stop", disabled=True,
                                         hint=f"dashboard unlockProtectiveStop, {UNLOCK_DELAY_S:.0f} s after the stop")
        with panel._run_tab:
            hidden = {"visible": panel.run_controls}
            self.task = gui.add_dropdown("Task", ch.tasks, initial_value=s.task, **hidden)
            self.condition = gui.add_dropdown("Condition", ch.conditions, initial_value=s.condition, **hidden)
            self.mode = gui.add_dropdown("Mode", ch.modes, initial_value=s.mode, **hidden)
            self.k = gui.add_number("K", initial_value=s.k, min=1, max=64, step=1, **hidden)
            self.episodes = gui.add_number("Episodes", initial_value=s.episodes, min=1, max=1000, step=1, **hidden)
            self.seed = gui.add_number("Seed", initial_value=s.seed, min=0, max=2**31 - 1, step=1, **hidden)
            self.start = gui.add_button("Start", color="green", hint="run the episodes set above")
        with panel._label_tab:
            self.label_for = gui.add_markdown("No trial yet.")
            self.outcome = gui.add_dropdown("Outcome", ("success", "failure"), initial_value="success")
            self.note = gui.add_text("Note", initial_value="")
            self.save_label = gui.add_button("Save label")
        self.start.on_click(lambda e: panel._guarded(e.client, "start", lambda: panel._start_from(self)))
        self.pause.on_click(lambda e: panel._guarded(e.client, "pause", lambda: panel._request(e.client, PAUSE)))
        self.halt.on_click(lambda e: panel._guarded(e.client, "halt", lambda: panel._request(e.client, HALT)))
        self.resume.on_click(lambda e: panel._guarded(e.client, "resume", lambda: panel._ask_resume(self)))
        self.abort.on_click(lambda e: panel._guarded(e.client, "abort", panel.channel.abort_run))
        self.unlock.on_click(lambda e: panel._guarded(e.client, "unlock", lambda: panel._unlock(e.client)))
        self.save_label.on_click(lambda e: panel._guarded(e.client, "label", lambda: panel._label_from(self)))

    def settings(self) -> RunSettings:
        return RunSettings(task=self.task.value, condition=self.condition.value, mode=self.mode.value,
                           k=int(self.k.value), episodes=int(self.episodes.value), seed=int(self.seed.value))


class Panel:
    """The viser operator panel over one :class:`OperatorChannel`.

    ``start_run(settings)`` runs the episodes a Start asks for (on a worker thread; it
    returns when they are done). ``host``/``port``: the bind (loopback by default; any other
    address needs ``token``). ``require_token`` forces the token on a loopback bind too.
    ``label_trials`` makes ``run`` wait for an outcome label after each trial (real arm).
    ``run_controls`` False hides task/condition/mode/K/episodes/seed (a campaign's spec sets them).
    """

    def __init__(self, channel: OperatorChannel, *, settings: RunSettings = RunSettings(),
                 choices: Choices | None = None, start_run: Callable[[RunSettings], object] | None = None,
                 host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
                 require_token: bool | None = None, label_trials: bool = False, update_hz: float = 5.0,
                 run_controls: bool = True, title: str = "reconvla-ur5 operator panel"):
        self.require_token = require_token_for(host, token, require_token)  # refuses before binding
        if not update_hz > 0:
            raise ValueError(f"panel update_hz: expected a positive rate, got {update_hz!r}")
        self.channel, self.settings, self.host, self.port, self.token = channel, settings, host, port, token
        self.choices = choices or Choices((settings.task,), (settings.condition,))
        self.start_run, self.update_hz, self.title = start_run, update_hz, title
        self.label_trials, self.run_controls = label_trials, run_controls
        channel.label_trials = label_trials
        self.feed = PanelFeed(channel)
        self.refusals: list[tuple[str, str]] = []  # (action, why) of refused commands, newest last
        self.run_error: str | None = None
        self.server = None
        self._clients: dict[int, _ClientControls] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._worker: threading.Thread | None = None
        self._drawn = {"version": -1, "decision": -1, "twin": None}
        self._protective_since: float | None = None
        self._status: dict = {}
        self._twin_root = None
        self._object_nodes: dict = {}

    # ------------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.server.get_port() if self.server else self.port}"

    def start(self) -> "Panel":
        """Bind, build the scene and the shared widgets, start the update thread."""
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.port, label=self.title, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self._build_scene()
        self._build_shared_gui()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(lambda client: self._clients.pop(client.client_id, None))
        self._thread = threading.Thread(target=self._update_loop, name="panel-update", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Close the channel (a waiting loop aborts, a label wait ends), stop serving."""
        self.channel.close()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.server is not None:
            self.server.stop()

    def wait_for_run(self, timeout_s: float | None = None) -> bool:
        """Block until the run a Start began has finished; False on timeout."""
        if self._worker is not None:
            self._worker.join(timeout_s)
            return not self._worker.is_alive()
        return True

    @property
    def client_count(self) -> int:
        return len(self._clients)

    # ------------------------------------------------------------------ building
    def _build_scene(self) -> None:
        from viser.extras import ViserUrdf

        from reconvla_ur5.robot.ur5 import urdf_path

        scene = self.server.scene
        scene.set_up_direction("+z")
        self.server.initial_camera.position = (1.05, -0.85, 0.7)
        self.server.initial_camera.look_at = (0.35, 0.0, 0.15)
        scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, position=(0.0, 0.0, -0.001))
        scene.add_frame("/ur5", show_axes=False, wxyz=BASE_LINK_WXYZ)
        self.urdf = ViserUrdf(self.server, urdf_path(), root_node_name="/ur5/urdf")
        self.urdf.update_cfg(np.zeros(len(self.urdf.get_actuated_joint_names())))
        self.tcp = scene.add_frame("/tcp", axes_length=0.08, axes_radius=0.004)
        # The 2F-85 is not in the URDF: a plain block from the flange to the TCP (tool z points along the fingers).
        scene.add_box("/tcp/gripper", color=(60, 60, 60), dimensions=(0.03, 0.085, 0.13), position=(0.0, 0.0, -0.075),
                      opacity=0.35)
        scene.add_frame("/base", axes_length=0.15, axes_radius=0.006)
        self._candidate_nodes = []

    def _build_shared_gui(self) -> None:
        import viser.uplot as up

        gui = self.server.gui
        self._status_html = gui.add_html(self._status_markup({}), order=0)
        self._progress = gui.add_markdown("**Trial:** none yet", order=1)
        self._controls_folder = gui.add_folder("Controls", order=2)
        x_scale = {"x": up.Scale(time=False, auto=True)}
        empty = np.zeros(2)  # uPlot derives its first x range from the first data
        with gui.add_folder("Plots", order=3):
            self._plot_smd = gui.add_uplot(
                (empty, empty, empty),
                (up.Series(label="t (s)"), up.Series(label="SMD", stroke="#1c7ed6", width=2),
                 up.Series(label="threshold", stroke="#e03131", width=1.5, dash=[6, 4])),
                title="SMD (Mahalanobis distance)", scales=x_scale, aspect=2.4)
            self._plot_cqr = gui.add_uplot(
                (empty, empty, empty, empty),
                (up.Series(label="t (s)"), up.Series(label="min", stroke="#2f9e44", width=1),
                 up.Series(label="max", stroke="#e03131", width=1),
                 up.Series(label="chosen", stroke="#1c7ed6", width=2.5, dash=[4, 3])),  # last: on top
                title="CQR bound (m)", scales=x_scale, aspect=2.4)
            self._plot_period = gui.add_uplot(
                (empty, empty, empty),
                (up.Series(label="t (s)"), up.Series(label="robot clock (ms)", stroke="#7048e8", width=2),
                 up.Series(label="wall, step (ms)", stroke="#868e96", width=1)),
                title="Decision period", scales=x_scale, aspect=2.4)
        with gui.add_folder("Cameras", order=4):
            self._cameras = gui.add_image(np.zeros((128, 256, 3), dtype=np.uint8), label=" | ".join(CAMERAS),
                                          format="jpeg", jpeg_quality=90)
        self._run_tab = gui.add_folder("Run", order=5)
        self._label_tab = gui.add_folder("Outcome label", order=6)

    def _on_connect(self, client) -> None:
        self._clients[client.client_id] = _ClientControls(self, client)

    # ------------------------------------------------------------------ commands
    def _guarded(self, client, action: str, do: Callable[[], object]) -> None:
        """Run a command if this client may control; otherwise refuse it, visibly."""
        controls = self._clients.get(client.client_id)
        if self.require_token and not token_matches(controls.token.value if controls else None, self.token):
            why = "this panel needs the operator token for controls; enter it in Token"
            self.refusals.append((action, why))
            log.warning("panel: refused %s from client %s: no valid token", action, client.client_id)
            client.add_notification(f"Refused: {action}", why, color="red", auto_close_seconds=8.0)
            return
        try:
            do()
        except Exception as err:  # an operator mistake must not take the panel down
            self.refusals.append((action, str(err)))
            client.add_notification(f"{action} failed", str(err), color="red", auto_close_seconds=8.0)

    def _request(self, client, what: str) -> None:
        if self.channel.status != "running":
            raise RuntimeError(f"nothing to {what}: the loop is {self.channel.status}")
        self.channel.request(what)
        client.add_notification(what.capitalize(), "sent; the loop stops before its next motion command",
                                auto_close_seconds=3.0)

    def start_run_now(self, settings: RunSettings) -> None:
        """Start ``settings`` on a worker thread (what the Start button does)."""
        if self.start_run is None:
            raise RuntimeError("this panel cannot start runs")
        if self._worker is not None and self._worker.is_alive():
            raise RuntimeError("a run is in progress; abort it first")
        self.settings = settings
        self.channel.run_aborted = False
        self.run_error = None
        self.feed.clear()

        def work():
            try:
                self.start_run(settings)
            except Exception as err:  # shown on the panel; the run has ended safely (run_episode's finally)
                self.run_error = f"{type(err).__name__}: {err}"
                log.exception("panel: run failed")

        self._worker = threading.Thread(target=work, name="panel-run", daemon=True)
        self._worker.start()

    def _start_from(self, controls: _ClientControls) -> None:
        settings = controls.settings()
        if settings.mode not in self.choices.modes or settings.k < 1 or settings.episodes < 1:
            raise ValueError(f"settings: mode must be one of {self.choices.modes}, K and episodes >= 1")
        self.start_run_now(settings)

    def _ask_resume(self, controls: _ClientControls) -> None:
        ch = self.channel
        if ch.status != "halted":
            raise RuntimeError(f"nothing to resume: the loop is {ch.status}")
        if ch.halt_reason == f"operator {PAUSE}":
            ch.resume()
            return
        client = controls.client
        with client.gui.add_modal("Resume after halt?") as modal:
            client.gui.add_markdown(f"The arm was stopped: **{ch.halt_reason}**.\n\n"
                                    "Check that the cell is clear and the state is safe before resuming.")
            confirm = client.gui.add_button("Confirm resume", color="red")
            cancel = client.gui.add_button("Cancel")

        def do_confirm(event):
            modal.close()
            self._guarded(event.client, "resume", ch.resume)

        confirm.on_click(do_confirm)
        cancel.on_click(lambda _: modal.close())

    def _unlock(self, client) -> None:
        trial = self.channel.trial or {}
        arm = trial.get("arm")
        if arm is None:
            raise RuntimeError("no robot connected yet")
        allowed, why = self._unlock_allowed()
        if not allowed:
            raise RuntimeError(why)
        with arm.lock:
            dash = arm.backend.dashboard
            if not dash.isConnected():
                dash.connect()
            dash.unlockProtectiveStop()
            still = bool(arm.receive.isProtectiveStopped())
        if still:
            raise RuntimeError("the controller is still protective-stopped after unlockProtectiveStop")
        self._protective_since = None
        client.add_notification("Protective stop unlocked", "the robot may be started again", color="green",
                                auto_close_seconds=5.0)

    def _unlock_allowed(self) -> tuple[bool, str]:
        if not self._status.get("protective"):
            return False, "the robot is not protective-stopped"
        if self.channel.status in ("running", "halted"):
            return False, "the loop is still running"
        waited = time.monotonic() - (self._protective_since or time.monotonic())
        if waited < UNLOCK_DELAY_S:
            return False, f"UR allows an unlock {UNLOCK_DELAY_S:.0f} s after the stop ({waited:.1f} s so far)"
        return True, ""

    def _label_from(self, controls: _ClientControls) -> None:
        trial = self.channel.trial
        if trial is None:
            raise RuntimeError("no trial to label yet")
        if not self.label_trials:
            raise RuntimeError("this run does not take outcome labels (real-arm trials do; --label-trials)")
        entry = self.channel.label(trial["name"], controls.outcome.value == "success", controls.note.value)
        controls.client.add_notification("Label saved", f"{trial['name']}: {controls.outcome.value}",
                                         color="green", auto_close_seconds=4.0)
        return entry

    # ------------------------------------------------------------------ drawing
    def _update_loop(self) -> None:
        period_s = 1.0 / self.update_hz
        while not self._stop.wait(period_s):
            try:
                self._update_once()
            except Exception:  # keep drawing; the loop does not depend on this thread
                log.exception("panel: update failed")

    def _update_once(self) -> None:
        trial = self.channel.trial or {}
        self._sync_twin(trial.get("twin"))
        now = time.monotonic()
        if self.feed.version != self._drawn["version"]:
            self._drawn["version"] = self.feed.version
            self._draw_robot()
        if (self.feed.version != self._drawn.get("plotted")
                and now - self._drawn.get("plots_at", 0.0) >= HEAVY_PERIOD_S):
            self._drawn["plotted"], self._drawn["plots_at"] = self.feed.version, now
            self._draw_plots()
        if (self.feed.decision_version != self._drawn["decision"]
                and now - self._drawn.get("decision_at", 0.0) >= HEAVY_PERIOD_S):
            self._drawn["decision"], self._drawn["decision_at"] = self.feed.decision_version, now
            self._draw_decision()
        self._status = self._read_status(trial)
        self._status_html.content = self._status_markup(self._status)
        self._progress.content = self._progress_markup(trial)
        allowed, _ = self._unlock_allowed()
        label_text = (f"Label for **{trial['name']}**" + (" — *waiting for your label*"
                                                          if self.channel.status == "labelling" else "")
                      if trial else "No trial yet.")
        for client_id, controls in list(self._clients.items()):
            try:
                controls.unlock.disabled = not allowed
                controls.label_for.content = label_text
            except RuntimeError:  # the browser left while this ran: viser removed its widgets
                self._clients.pop(client_id, None)

    def _draw_robot(self) -> None:
        r = self.feed.latest()
        if r is None or not r.reported:
            return
        self.urdf.update_cfg(np.asarray(r.reported["q"], dtype=float))
        pose = np.asarray(r.reported["tcp_pose_base"], dtype=float)
        self.tcp.position, self.tcp.wxyz = pose[:3], _wxyz(pose[3:])

    def _draw_decision(self) -> None:
        view = self.feed.decision
        if view is None:
            return
        paths = candidate_paths(view)  # (K, H+1, 3)
        k = paths.shape[0]
        colours = bound_colours(view.bounds, k)
        scene = self.server.scene
        others = [i for i in range(k) if i != view.index]
        if others:
            segs = np.concatenate([np.stack([paths[i, :-1], paths[i, 1:]], axis=1) for i in others])
            cols = np.concatenate([np.broadcast_to(colours[i], (paths.shape[1] - 1, 2, 3)) for i in others])
            scene.add_line_segments("/candidates/all", segs, cols.astype(np.uint8), thickness=2.0,
                                    thickness_units="screen")
        if view.index is not None:
            p = paths[view.index]
            scene.add_line_segments("/candidates/chosen", np.stack([p[:-1], p[1:]], axis=1), CHOSEN_RGB,
                                    thickness=5.0, thickness_units="screen")
        frames = [np.asarray(view.images[n]) for n in CAMERAS if n in view.images]
        if frames and all(f.shape == frames[0].shape for f in frames):
            self._cameras.image = np.concatenate(frames, axis=1)  # side by side: half the panel height

    def _draw_plots(self) -> None:
        s = self.feed.series()

        def put(handle, mask, x, *ys):
            if mask.sum() < 2:  # uPlot keeps a broken x range after an empty update
                x, ys, mask = np.zeros(2), [np.zeros(2)] * len(ys), np.ones(2, dtype=bool)
            handle.data = (np.ascontiguousarray(x[mask]), *(np.ascontiguousarray(y[mask]) for y in ys))

        put(self._plot_smd, np.isfinite(s.smd), s.t_s, s.smd, np.nan_to_num(s.smd_threshold, nan=0.0))
        put(self._plot_cqr, np.isfinite(s.cqr_chosen), s.cqr_t_s, s.cqr_min, s.cqr_max, s.cqr_chosen)
        put(self._plot_period, np.isfinite(s.period_ms) & np.isfinite(s.step_ms), s.t_s, s.period_ms, s.step_ms)

    def _sync_twin(self, twin) -> None:
        """Table and objects of the twin (rebuilt when a new episode brings a new twin),
        their poses refreshed while it runs."""
        if twin is not self._drawn["twin"]:
            self._drawn["twin"] = twin
            if self._twin_root is not None:
                self._twin_root.remove()  # children go with it
                self._twin_root = None
            if twin is not None:
                self._twin_root, self._object_nodes = _add_twin_scene(self.server.scene, twin)
        if twin is not None:
            for name, node in self._object_nodes.items():
                pos, quat = twin.object_pose(name)
                # resting objects jitter by micrometres: only a visible move is worth a message
                if (np.abs(np.asarray(pos) - node.position).max() > OBJECT_MOVE_M
                        or np.abs(np.asarray(quat) - node.wxyz).max() > OBJECT_TURN):
                    node.position, node.wxyz = pos, quat

    def _read_status(self, trial: dict) -> dict:
        r = self.feed.latest()
        status = {"loop": self.channel.status, "halt_reason": self.channel.halt_reason,
                  "zone": r.zone if r is not None else None, "event": r.event if r is not None else None,
                  "error": self.run_error}
        arm = trial.get("arm")
        if arm is not None:
            try:
                status["robot_mode"] = int(arm.receive.getRobotMode())
                status["safety_mode"] = int(arm.receive.getSafetyMode())
                status["protective"] = bool(arm.receive.isProtectiveStopped())
            except Exception as err:  # a disconnected backend: show that, keep going
                status["robot_error"] = str(err)
        if status.get("protective"):
            self._protective_since = self._protective_since or time.monotonic()
        else:
            self._protective_since = None
        return status

    @staticmethod
    def _status_markup(st: dict) -> str:
        def badge(label, value, colour="#495057"):
            return (f'<span style="display:inline-block;margin:2px 6px 2px 0;padding:2px 8px;border-radius:10px;'
                    f'background:{colour};color:white;font-size:0.85em"><b>{label}</b> {value}</span>')

        zone = st.get("zone")
        loop = st.get("loop", "idle")
        loop_colour = {"running": "#2f9e44", "halted": "#e03131", "labelling": "#f08c00"}.get(loop, "#495057")
        rm, sm = st.get("robot_mode"), st.get("safety_mode")
        prot = st.get("protective")
        parts = [badge("zone", zone or "—", ZONE_COLOURS.get(zone, "#495057")), badge("loop", loop, loop_colour),
                 badge("robot", f"{ROBOT_MODES.get(rm, rm)}" if rm is not None else "—"),
                 badge("safety", f"{SAFETY_MODES.get(sm, sm)}" if sm is not None else "—",
                       "#2f9e44" if sm == ur.SAFETY_MODE_NORMAL else ("#495057" if sm is None else "#e03131")),
                 badge("protective stop", "—" if prot is None else ("YES" if prot else "no"),
                       "#e03131" if prot else "#495057")]
        lines = ["".join(parts)]
        if loop == "halted" and st.get("halt_reason"):
            lines.append(f'<div style="color:#e03131;font-weight:bold">Halted: {st["halt_reason"]}</div>')
        if st.get("error"):
            lines.append(f'<div style="color:#e03131">Run failed: {st["error"]}</div>')
        if st.get("robot_error"):
            lines.append(f'<div style="color:#868e96">robot status unavailable: {st["robot_error"]}</div>')
        return '<div id="reconvla-status">' + "".join(lines) + "</div>"

    def _progress_markup(self, trial: dict) -> str:
        if not trial:
            return "**Trial:** none yet — set the run below and press Start."
        text = (f"**Trial {trial['index'] + 1} of {trial['total']}** · `{trial['name']}`  \n"
                f"cell: {trial['task']} / {trial['condition']} / {trial['mode']} (K={trial['k']}), seed {trial['seed']}")
        nxt = trial.get("next_setup")
        if nxt is None and trial["index"] + 1 < trial["total"]:
            nxt = ("the twin lays out the next scene itself" if trial.get("twin") is not None
                   else setup_instruction(trial["task"], trial["seed"] + 1))
        if nxt:
            text += f"  \n**Next set-up:** {nxt}"
        return text


def setup_instruction(task_name: str, seed: int) -> str:
    """Where to place each object for the trial with ``seed`` (the task's seeded layout,
    base frame; yaw about z), for a person setting up a real cell."""
    from reconvla_ur5.sim.tasks import load_task, sample_layout

    layout = sample_layout(load_task(task_name), seed)
    return "; ".join(f"{name} at x={x:.3f} m, y={y:.3f} m, yaw={np.degrees(yaw):.0f}°"
                     for name, (x, y, yaw) in layout.items())


def _add_twin_scene(scene, twin):
    """The twin's table and free objects as viser primitives: ``(root node, {object: node})``."""
    import mujoco

    m = twin.model
    nodes = {}

    def add_geoms(parent: str, body_id: int, only: str | None = None) -> None:
        for g in range(m.ngeom):
            if m.geom_bodyid[g] != body_id or (only is not None and m.geom(g).name != only):
                continue
            kind, size = m.geom_type[g], m.geom_size[g]
            rgb = tuple(int(255 * c) for c in m.geom_rgba[g][:3])
            pose = {"wxyz": m.geom_quat[g].copy(), "position": m.geom_pos[g].copy()}
            name = f"{parent}/g{g}"
            if kind == mujoco.mjtGeom.mjGEOM_BOX:
                scene.add_box(name, color=rgb, dimensions=2 * size, **pose)
            elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                scene.add_cylinder(name, radius=float(size[0]), height=float(2 * size[1]), color=rgb, **pose)
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                scene.add_icosphere(name, radius=float(size[0]), color=rgb, **pose)

    root = scene.add_frame("/twin", show_axes=False)
    add_geoms("/twin/table", 0, only="table")
    for name in twin.object_names:
        nodes[name] = scene.add_frame(f"/twin/objects/{name}", show_axes=False)
        add_geoms(f"/twin/objects/{name}", m.body(name).id)
    return root, nodes
