"""The operator page: the viser server and its browsers, in a process of its own.

:func:`run_page` is the page process's entry (started by
:class:`~reconvla_ur5.panel.server.Panel`). It draws each :class:`~.protocol.Snapshot` the
robot process sends and turns the operator's clicks into :class:`~.protocol.Command`\\ s.
Serialising the scene, plots and camera frames for browsers, and the web server itself, run
here, off the control loop's process and interpreter lock.

What it shows (server-wide, every browser sees the same): the UR5 from its URDF with the TCP
frame, in twin mode the table and the objects; the K candidate chunks of the last decision
as TCP polylines coloured by CQR bound (green low → red high), the chosen one thick and
blue; both camera frames; plots of SMD with its threshold, the chosen/min/max CQR bound and
the decision period; the zone, robot mode, safety mode and protective-stop state; the trial
in progress. Each browser gets its own controls (task, condition, mode, K, start, pause,
halt, resume with confirmation, abort, protective-stop unlock, outcome label, view) and,
when the panel needs it, its own token field: a client without the token watches, its
commands are refused here and never reach the robot process.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from reconvla_ur5.conventions import CAMERAS
from reconvla_ur5.control.operator import LoopStatus
from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel.feed import candidate_paths, series
from reconvla_ur5.panel.twin_scene import TwinNodes
from reconvla_ur5.access import token_matches
from reconvla_ur5.robot import interface as ur
from reconvla_ur5.rotations import quat_from_rotvec

log = logging.getLogger(__name__)

# Plots (the bulk of what goes to browsers besides frames) at most every 0.5 s: a software-
# rendered browser on the robot's machine keeps up, and nothing an operator reads is lost.
HEAVY_PERIOD_S = 0.5
ZONE_COLOURS = {"safe": "#2f9e44", "warning": "#f08c00", "failure": "#e03131"}
CHOSEN_RGB = (30, 120, 255)
BASE_LINK_WXYZ = (0.0, 0.0, 0.0, 1.0)  # URDF base_link is UR's Base turned by π about z (twin/constants.py)
HISTORY = 600  # plotted steps (one minute at 10 Hz)
CLOSE_UP = (np.array([0.04, 0.0, 0.0]), np.array([0.06, -0.32, 0.1]))  # look-at and eye offsets from the TCP (m): from the side


def run_page(options: p.PageOptions, snapshots, commands) -> None:
    """The page process: serve, report ``_ready`` (with the bound port) or ``_failed``, then
    draw snapshots until the robot process closes its end of the pipe."""
    if options.recording:  # record-demos --panel: the same process, pipes and token, another page
        from reconvla_ur5.panel.recording_page import RecordingPage as kind
    else:
        kind = Page
    page = kind(options, commands)
    try:
        page.start()
    except Exception as err:  # a port in use, a missing asset: the robot process reports it
        commands.send(p.Command(0, p.FAILED, {"error": f"{type(err).__name__}: {err}"}))
        return
    commands.send(p.Command(0, p.READY, {"port": page.server.get_port()}))
    try:
        while True:
            try:
                snap = snapshots.recv()
            except (EOFError, OSError):  # the robot process stopped the panel or is gone
                break
            try:
                page.apply(snap)
            except Exception:  # keep drawing; the loop does not depend on this process
                log.exception("panel page: update failed")
    finally:
        page.server.stop()


def _wxyz(rotvec) -> np.ndarray:
    x, y, z, w = quat_from_rotvec(rotvec)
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


def token_field(gui, shown: bool):
    """The operator-token box of one browser's controls (hidden when the panel needs none)."""
    return gui.add_text("Token", initial_value="", visible=shown,
                        hint="operator token: without it this browser can watch but not control")


class _ClientControls:
    """One browser's control widgets (client-scoped, so each has its own token)."""

    def __init__(self, page: "Page", client):
        self.client = client
        gui = client.gui
        s, ch = page.options.settings, page.options.choices
        with page._controls_folder:
            self.token = token_field(gui, page.options.require_token)
            self.halt = gui.add_button("Halt", color="red", hint="stop motion now (servoStop)")
            self.pause = gui.add_button("Pause", color="yellow", hint="stop at the next step and wait for Resume")
            self.resume = gui.add_button("Resume", color="blue", hint="continue after a halt (asks to confirm)")
            self.abort = gui.add_button("Abort", color="gray", hint="end the episode and the run")
            self.unlock = gui.add_button("Unlock protective stop", disabled=True,
                                         hint="dashboard unlockProtectiveStop, when UR allows it")
        with page._run_tab:
            hidden = {"visible": page.options.run_controls}
            self.task = gui.add_dropdown("Task", ch.tasks, initial_value=s.task, **hidden)
            self.condition = gui.add_dropdown("Condition", ch.conditions, initial_value=s.condition, **hidden)
            self.mode = gui.add_dropdown("Mode", ch.modes, initial_value=s.mode, **hidden)
            self.k = gui.add_number("K", initial_value=s.k, min=1, max=page.options.max_k, step=1, **hidden)
            self.episodes = gui.add_number("Episodes", initial_value=s.episodes, min=1, max=p.MAX_EPISODES, step=1,
                                           **hidden)
            self.seed = gui.add_number("Seed", initial_value=s.seed, min=0, max=p.MAX_SEED, step=1, **hidden)
            self.start = gui.add_button("Start", color="green", hint="run the episodes set above")
        with page._label_tab:
            self.label_for = gui.add_markdown("No trial yet.")
            self.outcome = gui.add_dropdown("Outcome", ("success", "failure"), initial_value="success")
            self.note = gui.add_text("Note", initial_value="")
            self.save_label = gui.add_button("Save label")
        with page._view_tab:
            self.follow = gui.add_checkbox("Follow the TCP", initial_value=False,
                                           hint="keep this browser's camera close to the TCP and the candidates")
            self.show_robot = gui.add_checkbox("Show robot", initial_value=True, hint="the UR5's meshes (all browsers)")

        def send(action):
            return lambda e: page.send(e.client, action, self)

        for button, action in ((self.start, p.START), (self.pause, p.PAUSE), (self.halt, p.HALT),
                               (self.resume, p.RESUME), (self.abort, p.ABORT), (self.unlock, p.UNLOCK),
                               (self.save_label, p.LABEL)):
            button.on_click(send(action))
        self.show_robot.on_update(lambda e: setattr(page.urdf, "show_visual", bool(self.show_robot.value)))
        self.follow.on_update(lambda e: page.follow(self))

    def settings(self) -> p.RunSettings:
        return p.RunSettings(task=self.task.value, condition=self.condition.value, mode=self.mode.value,
                             k=int(self.k.value), episodes=int(self.episodes.value), seed=int(self.seed.value))


class Page:
    """The viser server of the page process; ``commands``: the pipe to the robot process."""

    def __init__(self, options: p.PageOptions, commands):
        self.options, self._commands = options, commands
        self._send_lock = threading.Lock()  # viser runs callbacks on a pool of threads
        self.server = None
        self._clients: dict = {}
        self._records: deque = deque(maxlen=HISTORY)
        self._snap = p.Snapshot()
        self._plots_at = 0.0
        self._twin_id = None
        self._twin: TwinNodes | None = None
        self._tcp_position: np.ndarray | None = None  # of the last step that reported one

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Page":
        """Bind and build the scene and the shared widgets."""
        import viser

        o = self.options
        self.server = viser.ViserServer(host=o.host, port=o.port, label=o.title, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self._build_scene()
        self._build_shared_gui()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        return self

    def _on_connect(self, client) -> None:
        self._clients[client.client_id] = _ClientControls(self, client)
        self._report(p.CLIENTS, {"count": len(self._clients)})

    def _on_disconnect(self, client) -> None:
        self._clients.pop(client.client_id, None)
        self._report(p.CLIENTS, {"count": len(self._clients)})

    def _report(self, action: str, payload: dict, client_id: int = 0) -> None:
        with self._send_lock:
            try:
                self._commands.send(p.Command(client_id, action, payload))
            except (OSError, EOFError):  # the robot process is gone: run_page ends at its next read
                pass

    # ------------------------------------------------------------------ commands
    def send(self, client, action: str, controls: _ClientControls) -> None:
        """Send an operator action to the robot process if this client may control;
        otherwise refuse it here, visibly (the robot process logs the refusal)."""
        if self.refused(client, action, controls):
            return
        if action == p.RESUME and self._snap.loop == LoopStatus.HALTED and self._snap.resume_needs_confirmation:
            self._confirm_resume(client)
            return
        payload = {}
        if action == p.START:
            payload = {"settings": controls.settings()}
        elif action == p.LABEL:
            payload = {"trial": (self._snap.trial or {}).get("name"), "success": controls.outcome.value == "success",
                       "note": controls.note.value}
        self._report(action, payload, client.client_id)

    def refused(self, client, action: str, controls) -> bool:
        """Whether ``action`` is refused here: this client has not entered the token."""
        if self._may_control(controls):
            return False
        why = "this panel needs the operator token for controls; enter it in Token"
        self._report(p.REFUSED, {"action": action, "why": why}, client.client_id)
        client.add_notification(f"Refused: {action}", why, color="red", auto_close_seconds=8.0)
        return True

    def _may_control(self, controls: _ClientControls) -> bool:
        return not self.options.require_token or token_matches(controls.token.value, self.options.token)

    def follow(self, controls: _ClientControls) -> None:
        """Move a following browser's camera close to the TCP (the candidates are a few cm long)."""
        if controls.follow.value and self._tcp_position is not None:
            controls.client.camera.look_at = self._tcp_position + CLOSE_UP[0]
            controls.client.camera.position = self._tcp_position + CLOSE_UP[1]

    def _confirm_resume(self, client) -> None:
        with client.gui.add_modal("Resume after halt?") as modal:
            client.gui.add_markdown(f"The arm was stopped: **{self._snap.halt_reason}**.\n\n"
                                    "Check that the cell is clear and the state is safe before resuming.")
            confirm = client.gui.add_button("Confirm resume", color="red")
            cancel = client.gui.add_button("Cancel")

        def do_confirm(event):
            modal.close()
            controls = self._clients.get(event.client.client_id)
            if controls is not None and self._may_control(controls):
                self._report(p.RESUME, {"confirmed": True}, event.client.client_id)

        confirm.on_click(do_confirm)
        cancel.on_click(lambda _: modal.close())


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

    def _build_shared_gui(self) -> None:
        import viser.uplot as up

        gui = self.server.gui
        self._status_html = gui.add_html(status_markup({}), order=0)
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
        self._view_tab = gui.add_folder("View", order=7, expand_by_default=False)

    # ------------------------------------------------------------------ drawing
    def apply(self, snap: p.Snapshot) -> None:
        """Draw one snapshot: what changed in the scene, the plots, the status and the replies."""
        if snap.cleared:
            self._records.clear()
        self._records.extend(snap.records)
        self._snap = snap
        self._sync_twin(snap)
        if snap.records:
            self._draw_robot()
        now = time.monotonic()
        if snap.records and now - self._plots_at >= HEAVY_PERIOD_S:
            self._plots_at = now
            self._draw_plots()
        if snap.decision is not None:
            self._draw_decision(snap.decision)
        latest = self._records[-1] if self._records else None
        self._status_html.content = status_markup(
            {"loop": snap.loop, "halt_reason": snap.halt_reason, "error": snap.run_error,
             "zone": latest.zone if latest is not None else None, **snap.robot})
        self._progress.content = progress_markup(snap.trial)
        label_text = (f"Label for **{snap.trial['name']}**" + (" — *waiting for your label*"
                                                               if snap.loop == LoopStatus.LABELLING else "")
                      if snap.trial else "No trial yet.")
        for client_id, controls in list(self._clients.items()):
            try:
                controls.unlock.disabled = not snap.unlock[0]
                controls.label_for.content = label_text
            except RuntimeError:  # the browser left while this ran: viser removed its widgets
                self._clients.pop(client_id, None)
        for client_id, title, text, colour in snap.replies:
            controls = self._clients.get(client_id)
            if controls is not None:
                controls.client.add_notification(title, text, color=colour, auto_close_seconds=8.0)

    def _draw_robot(self) -> None:
        r = next((r for r in reversed(self._records) if r.reported), None)
        if r is None:
            return
        self.urdf.update_cfg(np.asarray(r.reported["q"], dtype=float))
        pose = np.asarray(r.reported["tcp_pose_base"], dtype=float)
        self.tcp.position, self.tcp.wxyz = pose[:3], _wxyz(pose[3:])
        self._tcp_position = pose[:3]
        for controls in list(self._clients.values()):
            self.follow(controls)

    def _draw_decision(self, view) -> None:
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
            path = paths[view.index]
            scene.add_line_segments("/candidates/chosen", np.stack([path[:-1], path[1:]], axis=1), CHOSEN_RGB,
                                    thickness=5.0, thickness_units="screen")
        frames = [np.asarray(view.images[n]) for n in CAMERAS if n in view.images]
        if frames and all(f.shape == frames[0].shape for f in frames):
            self._cameras.image = np.concatenate(frames, axis=1)  # side by side: half the panel height

    def _draw_plots(self) -> None:
        s = series(self._records)

        def put(handle, mask, x, *ys):
            if mask.sum() < 2:  # uPlot keeps a broken x range after an empty update
                x, ys, mask = np.zeros(2), [np.zeros(2)] * len(ys), np.ones(2, dtype=bool)
            handle.data = (np.ascontiguousarray(x[mask]), *(np.ascontiguousarray(y[mask]) for y in ys))

        put(self._plot_smd, np.isfinite(s.smd), s.t_s, s.smd, np.nan_to_num(s.smd_threshold, nan=0.0))
        put(self._plot_cqr, np.isfinite(s.cqr_chosen), s.cqr_t_s, s.cqr_min, s.cqr_max, s.cqr_chosen)
        put(self._plot_period, np.isfinite(s.period_ms) & np.isfinite(s.step_ms), s.t_s, s.period_ms, s.step_ms)

    def _sync_twin(self, snap: p.Snapshot) -> None:
        """Table and objects of the twin (rebuilt when a trial brings a new twin), their poses
        refreshed while it runs."""
        if snap.twin_id != self._twin_id:
            self._twin_id = snap.twin_id
            if self._twin is not None:
                self._twin.remove()
                self._twin = None
            if snap.twin is not None:
                self._twin = TwinNodes(self.server.scene, snap.twin)
        if self._twin is not None:
            self._twin.move(snap.objects)


def status_markup(st: dict) -> str:
    """The status block: zone, loop, robot and safety mode, protective stop, halt reason."""
    def badge(label, value, colour="#495057"):
        return (f'<span style="display:inline-block;margin:2px 6px 2px 0;padding:2px 8px;border-radius:10px;'
                f'background:{colour};color:white;font-size:0.85em"><b>{label}</b> {value}</span>')

    zone = st.get("zone")
    loop = st.get("loop", LoopStatus.IDLE)
    loop_colour = {LoopStatus.RUNNING: "#2f9e44", LoopStatus.HALTED: "#e03131",
                   LoopStatus.LABELLING: "#f08c00"}.get(loop, "#495057")
    rm, sm = st.get("robot_mode"), st.get("safety_mode")
    prot = st.get("protective")
    parts = [badge("zone", zone or "—", ZONE_COLOURS.get(zone, "#495057")), badge("loop", loop, loop_colour),
             badge("robot", f"{ur.ROBOT_MODE_NAMES.get(rm, rm)}" if rm is not None else "—"),
             badge("safety", f"{ur.SAFETY_MODE_NAMES.get(sm, sm)}" if sm is not None else "—",
                   "#2f9e44" if sm == ur.SAFETY_MODE_NORMAL else ("#495057" if sm is None else "#e03131")),
             badge("protective stop", "—" if prot is None else ("YES" if prot else "no"),
                   "#e03131" if prot else "#495057")]
    lines = ["".join(parts)]
    if loop == LoopStatus.HALTED and st.get("halt_reason"):
        lines.append(f'<div style="color:#e03131;font-weight:bold">Halted: {st["halt_reason"]}</div>')
    if st.get("error"):
        lines.append(f'<div style="color:#e03131">Run failed: {st["error"]}</div>')
    if st.get("robot_error"):
        lines.append(f'<div style="color:#868e96">robot status unavailable: {st["robot_error"]}</div>')
    return '<div id="reconvla-status">' + "".join(lines) + "</div>"


def progress_markup(trial: dict | None) -> str:
    """Trial i of N, its cell and the next set-up."""
    if not trial:
        return "**Trial:** none yet — set the run below and press Start."
    text = (f"**Trial {trial['index'] + 1} of {trial['total']}** · `{trial['name']}`  \n"
            f"cell: {trial['task']} / {trial['condition']} / {trial['mode']} (K={trial['k']}), seed {trial['seed']}")
    if trial.get("next_setup"):
        text += f"  \n**Next set-up:** {trial['next_setup']}"
    return text
