"""The recording panel, robot side: ``record-demos --panel`` watches and drives a recording session.

::

    panel = RecordingPanel(session, host="127.0.0.1", port=8080).start()   # panel.url
    session.run()          # the device and the page both feed the session
    panel.stop()

The run panel's machinery (:class:`~reconvla_ur5.panel.server.Panel`: the page process, its
pipes, the bind and token rules, the refusals and replies) serving the recording page
(:mod:`reconvla_ur5.panel.recording_page`): its snapshot thread polls
``session.status()`` and each camera's latest frame, its command thread hands every press to
``session.submit``, which checks it and leaves it to the session's next decision. A recording
has no control loop, so the base's operator channel stays idle.
"""

from __future__ import annotations

import dataclasses

from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel.server import Panel

MAX_LABEL_CHARS = 200  # an episode's note in summary.json, not a document
# The page's Start and Stop both toggle the session's "record": each says which it means, so a
# Start seen while recording (a second browser, the device) is refused instead of stopping it.
INTENTS = {"start": False, "stop": True}   # intent -> whether the session must be recording


class RecordingPanel(Panel):
    """The recording page over ``session`` (a :class:`~reconvla_ur5.teleop.session.RecordingSession`).

    ``host``/``port``/``token``/``require_token``: the page's bind and token, as
    :class:`Panel`'s; ``update_hz``: status and camera frames sent per second."""

    def __init__(self, session, *, host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
                 require_token: bool | None = None, update_hz: float = 5.0,
                 title: str = "reconvla-ur5 demonstration recording"):
        super().__init__(OperatorChannel(), host=host, port=port, token=token, require_token=require_token,
                         update_hz=update_hz, run_controls=False, title=title)
        self.options = dataclasses.replace(self.options, recording=True)
        self.session = session
        self._frame_seq: dict[str, int] = {}   # camera -> the last frame sent

    def _act(self, cmd: p.Command) -> tuple[str, str]:
        """One press from the page, to the session; raises to refuse (a red notification)."""
        if cmd.action != p.SESSION:
            raise ValueError(f"unknown recording panel action {cmd.action!r}; valid: {p.SESSION}")
        event, label, intent = cmd.payload.get("event"), cmd.payload.get("label", ""), cmd.payload.get("intent")
        if not isinstance(label, str) or len(label) > MAX_LABEL_CHARS:
            raise ValueError(f"label: expected a text of at most {MAX_LABEL_CHARS} characters")
        if intent is not None:
            if event != "record" or intent not in INTENTS:
                raise ValueError(f"intent: expected one of {list(INTENTS)} with the record event, got {intent!r}")
            if self.session.status().recording != INTENTS[intent]:
                raise RuntimeError("already recording" if intent == "start" else "no episode is being recorded")
        self.session.submit(event, label)
        return (f"Label set: {label!r}" if event == "label" else (intent or event).replace("_", " ").capitalize(),
                "sent to the session")

    def _snapshot(self) -> p.RecordingSnapshot:
        s = self.session
        snap = p.RecordingSnapshot(status=dataclasses.asdict(s.status()), tasks=tuple(t.name for t in s.tasks))
        for name, cam in s.cameras.items():
            frame = cam.latest()
            if frame is not None and frame.seq != self._frame_seq.get(name):
                self._frame_seq[name] = frame.seq
                snap.images[name] = frame.image
        while self._replies:
            snap.replies.append(self._replies.popleft())
        return snap
