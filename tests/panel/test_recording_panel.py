"""The recording panel (``record-demos --panel``) in a real browser over a real recording session.

The session records through the real ur_rtde client from ``twin-server --gripper`` with two
cameras from video files (``support.cells.recording_cell``); the operator's device is a
scripted one that holds still (the page is the operator here) or, through the command line,
the keyboard on the program's stdin beside the page. Headless chromium as in
test_panel_browser.py; the set is read back from its folder.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time

import pytest
from playwright.sync_api import Error as PlaywrightError
from playwright.sync_api import expect
from support.arm_demos import TASK, Recorder
from support.cells import recording_cell

from reconvla_ur5.control.build import open_ur5
from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.tasks import load_task
from reconvla_ur5.panel import protocol as p
from reconvla_ur5.panel.recording import RecordingPanel
from reconvla_ur5.robot.arm import make_arm
from reconvla_ur5.teleop.devices import ScriptedDevice
from reconvla_ur5.teleop.episode_store import EpisodeStore
from reconvla_ur5.teleop.session import RecordingSession

TOKEN = "operator-token-123"
TASKS = ["red_container_near_blue_bin", "wipes_near_red_cup"]
TIMEOUT_S = 60.0
# A camera's image on the page, drawn to a canvas: its mean RGB and its blob URL (new per frame).
IMAGE_PIXELS = """img => { const c = document.createElement("canvas"); c.width = img.naturalWidth;
  c.height = img.naturalHeight; const x = c.getContext("2d"); x.drawImage(img, 0, 0);
  const d = x.getImageData(0, 0, c.width, c.height).data; const m = [0, 0, 0];
  for (let i = 0; i < d.length; i += 4) { m[0] += d[i]; m[1] += d[i + 1]; m[2] += d[i + 2]; }
  const n = d.length / 4; return {rgb: m.map(v => v / n), width: c.width, src: img.src}; }"""


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait(predicate, what: str, timeout_s: float = TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)
    return value


def button(page, name: str):
    return page.get_by_role("button", name=name, exact=True)


def text_field(page, label: str):
    """The input after a viser widget's label (viser's inputs carry no accessible name)."""
    return page.locator(f"xpath=//*[normalize-space(text())='{label}']/following::input[1]")


def camera_image(page, name: str) -> dict:
    img = page.locator(f"xpath=//*[normalize-space(text())='{name}']/following::img[1]")
    img.wait_for(timeout=TIMEOUT_S * 1000)
    return img.evaluate(IMAGE_PIXELS)


def dismiss_notifications(page) -> None:
    """Close the notifications (viser's software-WebGL notice, replies) so none covers a button."""
    for close in page.locator(".mantine-Notification-closeButton").all():
        with contextlib.suppress(PlaywrightError):   # closed by itself meanwhile
            close.click(timeout=1000)


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    # The watchdog off: chromium's software rendering shares the test machine's two cores with
    # the session, whose 125 Hz stream a starved thread would let lapse past the controller's
    # 0.5 s (tests/teleop test the watchdog); the panel is what is tested here.
    with recording_cell(tmp_path_factory.mktemp("twin"), watchdog_hz=0.0) as made:
        yield made


@pytest.fixture
def session(twin, tmp_path):
    """A recording session of TASKS on the twin-server, running on a thread, with its set."""
    _, config, _ = twin
    cfg = load_config(config)
    store = EpisodeStore.open(tmp_path / "set", resume=False)
    backend, cameras = open_ur5(cfg)
    arm = make_arm(cfg, backend)
    s = RecordingSession(arm, cameras, store, [load_task(t) for t in TASKS], ScriptedDevice([]), mode="teleop",
                         teleop=cfg.teleop, decision_dt_s=cfg.loop.decision_dt_s,
                         max_frame_age_s=cfg.loop.max_frame_age_s, log=print)   # shown when a test fails
    ended = {}

    def run():   # as record-demos does: the arm closed as soon as the session ends
        try:
            ended["why"] = s.run()
        finally:
            ended["closed"] = arm.close()

    runner = threading.Thread(target=run, daemon=True)
    runner.start()
    yield s, store, runner, ended
    s.interrupt("test over")
    runner.join(30)
    assert "closed" in ended and ended["closed"] is None, ended
    for cam in cameras.values():
        cam.stop()
    backend.disconnect()
    store.close()


def test_the_page_records_discards_labels_and_shows_the_cameras(browser, session, artifacts):
    s, store, runner, ended = session
    panel = RecordingPanel(s, port=free_port(), token=TOKEN).start()
    page = browser.new_page()
    try:
        page.goto(f"{panel.url}/?fixedDpr=0.5")
        button(page, "Start").wait_for(timeout=TIMEOUT_S * 1000)
        wait(lambda: panel.client_count >= 1, "the browser's connection")
        dismiss_notifications(page)
        status = page.locator("#reconvla-recording")
        task0 = load_task(TASKS[0])
        expect(page.locator("#reconvla-task")).to_contain_text(task0.instruction, timeout=TIMEOUT_S * 1000)
        for t in TASKS:
            expect(page.locator(f'#reconvla-counts td[data-task="{t}"]')).to_have_text("0")
        expect(status).to_contain_text("not recording")

        # Without the token the page refuses, and nothing reaches the session.
        button(page, "Start").click()
        expect(page.get_by_text("Refused: record")).to_be_visible(timeout=TIMEOUT_S * 1000)
        time.sleep(0.5)
        assert not s.status().recording and panel.refusals[-1][0] == "record"
        text_field(page, "Token").fill(TOKEN)
        time.sleep(0.5)   # the browser sends a text's change a moment later, a click at once

        # The camera views: every camera's frames, new ones a few times a second.
        frames_a = {cam: camera_image(page, cam) for cam in ("scene", "wrist")}
        frames_b = wait(lambda: (f := camera_image(page, "scene"))["src"] != frames_a["scene"]["src"] and f,
                        "a new camera frame on the page")

        # A label, Start, Stop (save): the episode is in the set with the label, the page counts it.
        # (Short episodes: their video encoding shares the test machine's two cores with the twin.)
        text_field(page, "Label").fill("first take, slow")
        time.sleep(0.5)
        button(page, "Set label").click()
        wait(lambda: s.status().label == "first take, slow", "the label in the session")
        expect(page.locator("#reconvla-label")).to_have_text("first take, slow", timeout=TIMEOUT_S * 1000)
        dismiss_notifications(page)
        button(page, "Start").click()
        wait(lambda: s.status().frames >= 3, "frames of the first episode")
        expect(status).to_contain_text("RECORDING", timeout=TIMEOUT_S * 1000)
        button(page, "Stop (save)").click()
        wait(lambda: store.counts().get(TASKS[0]) == 1, "the saved episode in the set")
        expect(page.locator(f'#reconvla-counts td[data-task="{TASKS[0]}"]')).to_have_text(
            "1", timeout=TIMEOUT_S * 1000)
        expect(page.locator("#reconvla-tally")).to_contain_text("saved 1 this session")

        # Start, Discard: dropped, nothing added.
        dismiss_notifications(page)
        button(page, "Start").click()
        wait(lambda: s.status().frames >= 3, "frames of the second episode")
        button(page, "Discard").click()
        wait(lambda: s.status().discarded == 1, "the discarded episode")
        expect(page.locator("#reconvla-tally")).to_contain_text("dropped 1", timeout=TIMEOUT_S * 1000)
        assert not s.status().recording and store.counts() == {TASKS[0]: 1}

        # What a crafted client could send past the page: the robot side refuses it, the session sees nothing.
        for payload, why in (({"event": "home"}, "recording event: expected one of"),
                             ({"event": "label", "label": "x" * 201}, "label: expected a text of at most 200"),
                             ({"event": "label", "label": 7}, "label: expected a text"),
                             ({"event": "discard", "intent": "start"}, "intent: expected one of"),
                             ({"event": "record", "intent": "stop"}, "no episode is being recorded")):
            panel._handle(p.Command(1, p.SESSION, payload))   # the command thread's step
            assert panel.refusals[-1][0] == p.SESSION and why in panel.refusals[-1][1], (payload, panel.refusals)
        time.sleep(0.3)
        assert not s.status().recording and s.status().label == ""

        # Next task, the gripper, the speed.
        dismiss_notifications(page)
        button(page, "Next task").click()
        expect(page.locator("#reconvla-task")).to_contain_text(load_task(TASKS[1]).instruction,
                                                               timeout=TIMEOUT_S * 1000)
        scale = s.status().speed_scale
        button(page, "Gripper").click()
        button(page, "Slower").click()
        wait(lambda: s.status().grip_closed and s.status().speed_scale < scale, "the gripper and the speed")
        expect(status).to_contain_text("gripper closed", timeout=TIMEOUT_S * 1000)
        expect(status).to_contain_text(f"speed ×{s.status().speed_scale:.2f}", timeout=TIMEOUT_S * 1000)
        page.screenshot(path=str(artifacts[0] / "recording-panel.png"))
        page.screenshot(path=str(artifacts[1] / "recording-panel.png"))

        # Quit: the session ends.
        dismiss_notifications(page)
        button(page, "Quit").click()
        runner.join(TIMEOUT_S)
        assert ended.get("why") == "quit by the operator"
    finally:
        page.close()
        panel.stop()
    assert store.close() == []
    summary = json.loads((store.root / "summary.json").read_text())
    assert [(e["task"], e["label"]) for e in summary["episodes"]] == [(TASKS[0], "first take, slow")]
    # The camera frames on the page are the videos': red only (the frame's index in the red channel), changing.
    for f in (*frames_a.values(), frames_b):
        r, g, b = f["rgb"]
        assert f["width"] == 64 and r > 5 and g < 8 and b < 8, f
    assert abs(frames_a["scene"]["rgb"][0] - frames_b["rgb"][0]) > 3, (frames_a, frames_b)


def test_record_demos_panel_off_loopback_without_token_is_refused_before_connecting(tmp_path, capsys,
                                                                                    monkeypatch):
    from reconvla_ur5.jobs import record_demos

    def no_page(*a, **k):
        raise AssertionError("the page process was started")

    monkeypatch.setattr(RecordingPanel, "start", no_page)
    base = ["--task", TASK, "--out", str(tmp_path / "set"), "--host", "127.0.0.254", "--panel"]
    assert record_demos.main(["--robot", "ur5", *base, "--panel-host", "192.0.2.1"]) == 2
    err = capsys.readouterr().err
    assert "needs an operator token" in err and len(err.strip().splitlines()) == 1
    assert record_demos.main(["--robot", "ur5", *base, "--panel-port", "70000"]) == 2
    assert "--panel-port: expected 0..65535" in capsys.readouterr().err
    assert record_demos.main([*base, "--episodes", "1"]) == 2
    assert "--panel: the recording panel drives an operator's session (--robot ur5)" in capsys.readouterr().err
    assert not (tmp_path / "set").exists()


@pytest.mark.slow
def test_record_demos_panel_and_keyboard_feed_one_session(browser, twin, tmp_path):
    """The command as an operator runs it: ``--panel`` beside the keyboard on stdin. The page
    starts an episode, the keyboard's Enter saves it, the page quits. (About a minute on two
    busy cores; the short version: the page test above over the same session class, and the
    command's bind refusal.)"""
    host, config, _ = twin
    out = tmp_path / "set"
    rec = Recorder.start(host, config, out, "--panel", "--panel-port", str(free_port()))
    page = browser.new_page()
    try:
        rec.wait_for("recording panel http://")
        url = next(line for line in rec.lines if "recording panel http://" in line).split("panel ")[1].strip()
        page.goto(f"{url}/?fixedDpr=0.5")
        expect(page.locator("#reconvla-task")).to_contain_text(load_task(TASK).instruction,
                                                               timeout=TIMEOUT_S * 1000)
        dismiss_notifications(page)
        button(page, "Start").click()
        rec.wait_for(f"recording {TASK}")
        time.sleep(0.8)
        rec.keys("\n")   # Enter on the keyboard: stop (save)
        rec.wait_for("saved episode 0")
        expect(page.locator(f'#reconvla-counts td[data-task="{TASK}"]')).to_have_text("1", timeout=TIMEOUT_S * 1000)
        button(page, "Quit").click()
        assert rec.process.wait(TIMEOUT_S) == 0, "\n".join(rec.lines[-20:])
    finally:
        page.close()
        if rec.process.poll() is None:
            rec.process.kill()
    assert "quit by the operator" in "\n".join(rec.lines)
    summary = json.loads((out / "summary.json").read_text())
    assert [e["task"] for e in summary["episodes"]] == [TASK]
