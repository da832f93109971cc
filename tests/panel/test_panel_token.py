"""The panel's token and its run settings, through the real viser server on 127.0.0.1.

A browser is not needed to press a button: :class:`ViserClient` speaks viser's websocket
protocol (zstd-compressed msgpack down, plain msgpack up) as its web client does, and — like
a crafted client could — sends values the page's widgets would never let a browser type.
"""

from __future__ import annotations

import collections
import socket
import threading
import time

import msgspec
import pytest
import viser
import zstandard
from support.cells import make_cell
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from reconvla_ur5.control.config import MAX_K
from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.panel.protocol import MAX_EPISODES, MAX_SEED, Choices, RunSettings
from reconvla_ur5.panel.server import Panel, check_settings

TOKEN = "operator-token-123"
CHOICES = Choices(("wipes_near_red_cup",), ("standard",))
TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ViserClient:
    """One viser client: the widgets it was given (label → uuid) and the notifications shown to it."""

    def __init__(self, panel: Panel):
        self._zstd = zstandard.ZstdDecompressor()
        self.ws = connect(f"ws://127.0.0.1:{panel.port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                          open_timeout=TIMEOUT_S)
        self.widgets: dict[str, str] = {}
        self.notes: collections.deque = collections.deque()
        # viser announces a client to the page (which then adds its controls) once it reports its camera.
        self._send({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [1.0, 0.0, 0.0],
                    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640,
                    "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0]})
        # the page counts a client once its controls (and their callbacks) are all in place
        self.wait_for(lambda: panel.client_count >= 1 and {"Start", "K", "Episodes", "Token"} <= set(self.widgets),
                      "the client's controls")

    def _send(self, message: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def set(self, label: str, value) -> None:
        """What a browser sends when the widget ``label`` changes (a button: when it is clicked)."""
        self._send({"type": "GuiUpdateMessage", "uuid": self.widgets[label], "updates": {"value": value}})

    def _pump(self) -> None:
        try:
            raw = self.ws.recv(timeout=0.2)
        except TimeoutError:
            return
        except ConnectionClosed:  # e.g. `run --panel-exit` after a run this client should not have started
            raise AssertionError(f"the panel stopped serving; notifications so far: {list(self.notes)}") from None
        size, packed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
        for m in msgspec.msgpack.decode(self._zstd.decompress(raw[16:16 + packed], max_output_size=size))["messages"]:
            props = m.get("props") if isinstance(m.get("props"), dict) else {}
            if "label" in props and "uuid" in m:
                self.widgets[props["label"]] = m["uuid"]
            if m["type"] == "NotificationShowMessage":
                self.notes.append((props["title"], props["body"]))

    def wait_for(self, predicate, what: str):
        deadline = time.monotonic() + TIMEOUT_S
        while not predicate():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            self._pump()

    def next_note(self) -> tuple[str, str]:
        self.wait_for(lambda: self.notes, "a notification")
        return self.notes.popleft()

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    return make_cell(tmp_path_factory.mktemp("cell"))


def test_run_panel_with_a_token_on_loopback_requires_it(cell, tmp_path, capsys, monkeypatch):
    """``run --panel --panel-token T`` on 127.0.0.1: Start without the token (or with a wrong
    one) is refused, with the token it runs the episodes."""
    from reconvla_ur5.jobs import run

    panels, start = [], Panel.start
    monkeypatch.setattr(Panel, "start", lambda self: panels.append(self) or start(self))
    text = (cell / "sim.toml").read_text()
    assert "decision_timeout_s = 5.0" in text  # a loaded machine must not end the episode by the wall-clock watchdog
    config = tmp_path / "cell.toml"
    config.write_text(text.replace("decision_timeout_s = 5.0", "decision_timeout_s = 120.0"))
    out, result = tmp_path / "out", {}
    argv = ["--config", str(config), "--k", "2", "--max-steps", "2", "--no-smd-gate", "--quiet", "--out", str(out),
            "--panel", "--panel-port", str(free_port()), "--panel-token", TOKEN, "--panel-exit"]
    serving = threading.Thread(target=lambda: result.setdefault("rc", run.main(argv)), daemon=True)
    serving.start()
    deadline = time.monotonic() + TIMEOUT_S
    while not (panels and panels[0].port):
        assert time.monotonic() < deadline and serving.is_alive(), "the panel did not start"
        time.sleep(0.1)
    client = ViserClient(panels[0])
    try:
        client.set("Start", True)
        assert client.next_note()[0] == "Refused: start"
        client.set("Token", "wrong-token-000")
        client.set("Start", True)
        assert client.next_note()[0] == "Refused: start"
        client.set("Token", TOKEN)
        client.set("Start", True)
        assert client.next_note()[0] == "Started"
        serving.join(TIMEOUT_S)
    finally:
        client.close()
    assert not serving.is_alive() and result["rc"] == 0
    assert "(controls need the token)" in capsys.readouterr().out
    assert (out / "summary.json").is_file() and not (out / "start-2").exists()  # the one start with the token


def test_out_of_range_settings_are_refused_with_a_message_to_the_operator():
    starts = []
    panel = Panel(OperatorChannel(), settings=RunSettings(k=4), choices=CHOICES, start_run=starts.append,
                  port=free_port()).start()
    client = ViserClient(panel)
    try:
        for label, name, bad, good in (("K", "K", MAX_K + 1, 4), ("K", "K", 0, 4), ("K", "K", 10**12, 4),
                                       ("Episodes", "episodes", MAX_EPISODES + 1, 1), ("Episodes", "episodes", 0, 1),
                                       ("Seed", "seed", -1, 0), ("Seed", "seed", MAX_SEED + 1, 0)):
            client.set(label, bad)
            client.set("Start", True)
            title, body = client.next_note()
            assert title == "start failed", (title, body)
            assert body.startswith(f"{name}: expected an integer in ") and body.endswith(f"got {bad}"), body
            client.set(label, good)
        assert starts == [] and panel.wait_for_run(0)
        client.set("K", MAX_K)
        client.set("Episodes", MAX_EPISODES)
        client.set("Start", True)
        assert client.next_note()[0] == "Started"
        assert panel.wait_for_run(TIMEOUT_S)
        assert [(s.k, s.episodes) for s in starts] == [(MAX_K, MAX_EPISODES)]
    finally:
        client.close()
        panel.stop()


@pytest.mark.parametrize("settings, match", [
    (RunSettings(task="../../etc"), r"task: expected one of \['wipes_near_red_cup'\]"),
    (RunSettings(mode="best"), "mode: expected one of"),
    (RunSettings(k=True), "K: expected an integer in 1..64, got True"),
    (RunSettings(episodes=2.5), "episodes: expected an integer"),
])
def test_check_settings_names_the_first_wrong_setting(settings, match):
    with pytest.raises(ValueError, match=match):
        check_settings(settings, CHOICES)


def test_run_panel_refuses_episodes_beyond_the_panels_maximum_before_binding(monkeypatch, capsys):
    from reconvla_ur5.jobs import run

    def no_page(*a, **k):
        raise AssertionError("the page process was started")

    monkeypatch.setattr(Panel, "start", no_page)
    assert run.main(["--panel", "--episodes", str(MAX_EPISODES + 1), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"episodes: expected an integer in 1..{MAX_EPISODES}" in err and len(err.strip().splitlines()) == 1
