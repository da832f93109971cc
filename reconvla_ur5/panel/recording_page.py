"""The recording page (``record-demos --panel``), in the page process of the run panel.

What it shows (every browser the same): the task and its instruction, whether an episode is
being recorded and its frames, the teleop state (deadman, speed scale, gripper, the ramped
twist), the episodes per task in the set, saved / saving / dropped counts, the session's last
message, and every camera's latest frame. Each browser gets its own controls — Start, Stop
(save), Discard, Next task, a label and Set label, Gripper, Faster, Slower, Quit — and, when
the panel needs it, its own token field: a client without the token watches, its presses are
refused here and never reach the robot process. A press that gets through becomes one
``session`` :class:`~.protocol.Command`, checked again by the session.
"""

from __future__ import annotations

import html

import numpy as np

from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel.page import Page, token_field

RECORDING_COLOUR, IDLE_COLOUR, GREY = "#e03131", "#495057", "#868e96"


class _RecordingControls:
    """One browser's buttons (client-scoped, so each has its own token)."""

    def __init__(self, page: RecordingPage, client):
        self.client = client
        gui = client.gui
        with page._controls_folder:
            self.token = token_field(gui, page.options.require_token)
            self.start = gui.add_button("Start", color="green", hint="start recording an episode of the task")
            self.stop = gui.add_button("Stop (save)", color="blue", hint="end the episode and save it to the set")
            self.discard = gui.add_button("Discard", color="red", hint="end the episode without saving it")
            self.next_task = gui.add_button("Next task", hint="the next task of the set (between episodes)")
            self.label = gui.add_text("Label", initial_value="", hint="a note saved with the next episode")
            self.set_label = gui.add_button("Set label")
            self.grip = gui.add_button("Gripper", hint="open / close the gripper")
            self.faster = gui.add_button("Faster", hint="raise the teleop speed scale")
            self.slower = gui.add_button("Slower", hint="lower the teleop speed scale")
            self.quit = gui.add_button("Quit", color="gray", hint="end the session (an open episode is dropped)")

        def press(event, **payload):
            return lambda e: page.press(e.client, self, event, payload)

        self.start.on_click(press("record", intent="start"))
        self.stop.on_click(press("record", intent="stop"))
        self.set_label.on_click(lambda e: page.press(e.client, self, "label", {"label": self.label.value}))
        for button, event in ((self.discard, "discard"), (self.next_task, "next_task"), (self.grip, "grip"),
                              (self.faster, "faster"), (self.slower, "slower"), (self.quit, "quit")):
            button.on_click(press(event))


class RecordingPage(Page):
    """The run page's server, token and process, with the recording session's view and buttons."""

    def _build_scene(self) -> None:
        self.server.scene.set_up_direction("+z")

    def _build_shared_gui(self) -> None:
        gui = self.server.gui
        self._status_html = gui.add_html(recording_markup(None, ()), order=0)
        self._controls_folder = gui.add_folder("Controls", order=1)
        self._cameras_folder = gui.add_folder("Cameras", order=2)
        self._camera_images: dict = {}

    def _on_connect(self, client) -> None:
        self._clients[client.client_id] = _RecordingControls(self, client)
        self._report(p.CLIENTS, {"count": len(self._clients)})

    def press(self, client, controls: _RecordingControls, event: str, payload: dict) -> None:
        """Send one press to the robot process if this client may control (else refused here)."""
        if self.refused(client, event, controls):
            return
        self._report(p.SESSION, {"event": event, **payload}, client.client_id)

    def apply(self, snap: p.RecordingSnapshot) -> None:
        """Draw one snapshot: the status block, the new camera frames, the buttons' states, the replies."""
        st = snap.status
        self._status_html.content = recording_markup(st, snap.tasks)
        for name, image in snap.images.items():
            handle = self._camera_images.get(name)
            if handle is None:
                with self._cameras_folder:
                    self._camera_images[name] = self.server.gui.add_image(np.asarray(image), label=name,
                                                                          format="jpeg", jpeg_quality=85)
            else:
                handle.image = np.asarray(image)
        for client_id, c in list(self._clients.items()):
            try:
                c.start.disabled = st["recording"]
                c.stop.disabled = c.discard.disabled = not st["recording"]
                c.next_task.disabled = st["recording"]
            except RuntimeError:  # the browser left while this ran: viser removed its widgets
                self._clients.pop(client_id, None)
        for client_id, title, text, colour in snap.replies:
            controls = self._clients.get(client_id)
            if controls is not None:
                controls.client.add_notification(title, text, color=colour,
                                                 auto_close_seconds=3.0 if colour == "green" else 8.0)


def recording_markup(st: dict | None, tasks: tuple[str, ...]) -> str:
    """The status block (``#reconvla-recording``); every text from the session is escaped (a
    label comes from a browser)."""
    if st is None:
        return '<div id="reconvla-recording">waiting for the recording session…</div>'
    e = html.escape

    def badge(label, value, colour=IDLE_COLOUR):
        return (f'<span style="display:inline-block;margin:2px 6px 2px 0;padding:2px 8px;border-radius:10px;'
                f'background:{colour};color:white;font-size:0.85em"><b>{label}</b> {value}</span>')

    recording = st["recording"]
    badges = [badge("episode", f"RECORDING · {st['frames']} frames" if recording else "not recording",
                    RECORDING_COLOUR if recording else IDLE_COLOUR),
              badge(e(st["mode"]), e(st["device"]))]
    if st["mode"] == "teleop":
        badges += [badge("deadman", "held" if st["deadman"] else "released", "#2f9e44" if st["deadman"] else GREY),
                   badge("speed", f"×{st['speed_scale']:.2f}")]
    badges.append(badge("gripper", "closed" if st["grip_closed"] else "open"))
    twist = " ".join(f"{v:+.3f}" for v in st["twist"])
    counts = st["counts"]
    rows = "".join(f'<tr{" style=font-weight:bold" if t == st["task"] else ""}><td>{e(t)}</td>'
                   f'<td style="text-align:right;padding-left:12px" data-task="{e(t)}">{counts.get(t, 0)}</td></tr>'
                   for t in tasks)
    extra = [t for t in counts if t not in tasks]   # a resumed set may hold other tasks
    rows += "".join(f'<tr style="color:{GREY}"><td>{e(t)}</td><td style="text-align:right;padding-left:12px" '
                    f'data-task="{e(t)}">{counts[t]}</td></tr>' for t in extra)
    label = f' · label for the next episode: <i id="reconvla-label">{e(st["label"])}</i>' if st["label"] else ""
    stale = f' · <span style="color:{RECORDING_COLOUR}">{st["stale_frames"]} stale frames</span>' \
        if st["stale_frames"] else ""
    return (f'<div id="reconvla-recording">{"".join(badges)}'
            f'<div id="reconvla-task" style="margin:6px 0"><b>{e(st["task"])}</b> — {e(st["instruction"])}</div>'
            f'<div style="font-family:monospace;font-size:0.85em">twist (m/s, rad/s) {twist}</div>'
            f'<table id="reconvla-counts" style="margin:6px 0;font-size:0.9em">{rows}</table>'
            f'<div id="reconvla-tally">saved {st["saved_this_session"]} this session · saving {st["saving"]} · '
            f'dropped {st["discarded"]}{stale}{label}</div>'
            f'<div id="reconvla-message" style="color:{GREY};margin-top:4px">{e(st["message"])}</div></div>')
