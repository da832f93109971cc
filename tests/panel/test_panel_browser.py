"""The operator panel in a real browser: Debian's chromium, headless, driven by Playwright.

One browser for the module; each test serves its own panel on a free 127.0.0.1 port over a
real twin run through ``reconvla-ur5 run``'s ``run_episodes`` (the sim cell of conftest.py).
Screenshots are kept under the folder the ``artifacts`` fixture prints.

Software WebGL (SwiftShader) shares the test machine's two cores with the loop, so the page
renders its 3-D view at half resolution (viser's ``fixedDpr``), each test takes one viewport
screenshot and crops the elements it checks from it (an element screenshot re-renders the
page), and scrolling is one DOM call (the status block is re-rendered several times a second,
so a locator's element can be replaced between Playwright's find and its scroll).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import expect
from support.viser_scene import ReceivedScene

from reconvla_ur5.control import records as rec
from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.control.episode import run_episodes
from reconvla_ur5.envs.objects import catalogue_entry
from reconvla_ur5.panel.page import CHOSEN_RGB
from reconvla_ur5.panel.protocol import Choices, RunSettings
from reconvla_ur5.panel.server import Panel

TOKEN = "operator-token-123"
TIMEOUT_MS = 60_000


def free_port(host: str = "127.0.0.1") -> int:
    import socket

    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


class Served:
    """A panel over a fresh operator channel whose Start runs ``run_episodes`` into ``out``;
    ``records`` logs every step's record."""

    def __init__(self, cfg, out: Path, *, max_steps: int, **panel_kwargs):
        self.channel = OperatorChannel()
        self.out, self.records = out, []
        self.channel.subscribe(self.records.append)

        def start_run(s: RunSettings):
            run_episodes(cfg.replace("reliability", mode=s.mode, k=s.k), task_name=s.task, condition=s.condition,
                         episodes=s.episodes, seed=s.seed, out=out, max_steps=max_steps,
                         operator=self.channel)

        self.panel = Panel(self.channel, settings=RunSettings(k=cfg.reliability.k), start_run=start_run,
                           choices=Choices(("wipes_near_red_cup",), ("standard",)), port=free_port(),
                           **panel_kwargs).start()

    def wait(self, predicate, timeout_s=60.0, what="condition"):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                last = self.records[-1] if self.records else None
                raise AssertionError(f"timed out waiting for {what} (loop status {self.channel.status}, "
                                     f"{len(self.records)} steps, last event {last and last.event}: "
                                     f"{last and last.detail}, run error {self.panel.run_error})")
            time.sleep(0.02)

    def events(self, event):
        return [r for r in self.records if r.event == event]

    def close(self):
        self.panel.stop()  # closes the channel: a halted or labelling run ends
        assert self.panel.wait_for_run(30)


@pytest.fixture
def serve(cell, tmp_path):
    made = []

    def make(max_steps=400, cfg=None, **kw):
        made.append(Served(cfg or cell, tmp_path / f"out{len(made)}", max_steps=max_steps, **kw))
        return made[-1]

    yield make
    for s in made:
        s.close()


def ungated(cfg):
    """The cell without the SMD gate (the drifting arm would halt it) and without a hold limit."""
    return cfg.replace("reliability", smd_gate=False).replace("loop", max_hold_steps=10_000)


def open_page(browser, served: Served, dpr: float = 0.5):
    page = browser.new_page()
    connect(page, served, dpr)
    return page


def connect(page, served: Served, dpr: float = 0.5) -> None:
    """Load the panel in ``page`` and wait until the server counts it as a client."""
    page.goto(f"{served.panel.url}/?fixedDpr={dpr}")
    page.get_by_role("button", name="Halt", exact=True).wait_for(timeout=TIMEOUT_MS)
    served.wait(lambda: served.panel.client_count >= 1, what="the browser's connection")
    close = page.locator(".mantine-Notification-closeButton")  # viser's "software WebGL" notice
    try:
        close.first.click(timeout=3000)
    except Exception:  # noqa: BLE001 — not shown (or already gone): nothing to close
        pass


def field(page, label: str):
    """The input that follows a viser widget's label (viser's inputs carry no accessible name)."""
    return page.locator(f"xpath=//*[normalize-space(text())='{label}']/following::input[1]")


def open_view(page) -> None:
    """Expand the View folder (closed by default) and bring it into view."""
    box = field(page, "Show robot")
    if not box.is_visible():
        page.get_by_text("View", exact=True).click()
    box.wait_for(timeout=TIMEOUT_MS)
    box.scroll_into_view_if_needed()


def scroll_to(page, selector: str) -> None:
    """Scroll ``selector`` into view in one DOM call (see the module docstring)."""
    assert page.evaluate("s => { const e = document.querySelector(s); if (e) e.scrollIntoView(); return !!e; }",
                         selector), f"{selector} is not on the page"


# The status block's and the first two plots' boxes in one DOM call: the panel re-renders them
# several times a second, and a locator's bounding_box() on an element replaced between its find
# and its measure returns None.
PLOT_BOXES = """() => {
  const box = e => { const r = e.getBoundingClientRect(); return {x: r.x, y: r.y, width: r.width, height: r.height}; };
  const plots = [...document.querySelectorAll(".uplot")].map(p => p.querySelector("canvas"));
  return [box(document.querySelector("#reconvla-status")), box(plots[0]), box(plots[1])];
}"""


def decode(png: bytes) -> np.ndarray:
    """A viewport screenshot (``page.screenshot()``: the page as the operator sees it) as RGB."""
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def crop(shot: np.ndarray, box: dict) -> np.ndarray:
    """The part of a viewport screenshot inside a Playwright bounding box."""
    x0, y0 = max(int(box["x"]), 0), max(int(box["y"]), 0)
    return shot[y0:int(box["y"] + box["height"]), x0:int(box["x"] + box["width"])]


def eventually(page, measure, holds, timeout_s: float = 30.0):
    """Viewport screenshots until ``holds(measure(rgb))``: software WebGL on a busy machine
    shows a change after a varying delay. Returns the last ``(png, measurement)``."""
    deadline = time.monotonic() + timeout_s
    while True:
        png = page.screenshot()
        measured = measure(decode(png))
        if holds(measured) or time.monotonic() > deadline:
            return png, measured
        time.sleep(0.5)


def coloured_pixels(rgb_image: np.ndarray, rgb, tol=40) -> int:
    return int((np.abs(rgb_image - np.array(rgb)).max(axis=2) < tol).sum())


def test_page_shows_robot_candidates_plots_and_cameras(browser, serve, cell, artifacts):
    s = serve(cfg=ungated(cell), max_steps=150)
    page = open_page(browser, s)
    page.get_by_role("button", name="Start", exact=True).click()
    s.wait(lambda: len(s.records) >= 12, what="12 steps")
    scroll_to(page, "#reconvla-status")  # Start scrolled the side panel down to the Run folder
    plots = page.locator(".uplot")
    assert plots.count() == 3
    where = {}

    def locate():  # after each scroll: the side panel's blocks change height as the run goes on
        status, where["smd"], where["cqr"] = page.evaluate(PLOT_BOXES)
        where["view"] = {"x": 0, "y": 0, "width": status["x"] - 20, "height": page.viewport_size["height"]}

    locate()
    grey = (155, 160, 165)  # the UR5's DAE visuals: light grey links, blue-grey joint caps

    def drawn(rgb):  # what the page shows once the camera move and a few panel updates reach it
        smd_plot, cqr_plot, view = crop(rgb, where["smd"]), crop(rgb, where["cqr"]), crop(rgb, where["view"])
        return {"chosen candidate": coloured_pixels(view, CHOSEN_RGB, tol=30),  # its polyline
                "robot": coloured_pixels(view, grey),
                "SMD line": coloured_pixels(smd_plot, (0x1c, 0x7e, 0xd6), tol=30),
                "SMD threshold": coloured_pixels(smd_plot, (0xe0, 0x31, 0x31), tol=30),  # thin, dashed
                "chosen CQR bound": coloured_pixels(cqr_plot, (0x1c, 0x7e, 0xd6), tol=30)}

    def toggle(label):  # a View checkbox, then back to where the checks look
        open_view(page)
        field(page, label).click()
        scroll_to(page, "#reconvla-status")
        locate()

    # the robot at the initial camera, where it fills much of the view: shown, then hidden
    _, with_robot = eventually(page, drawn, lambda d: d["robot"] > 2000)
    toggle("Show robot")
    _, without_robot = eventually(page, drawn, lambda d: d["robot"] + 2000 < with_robot["robot"])
    assert with_robot["robot"] > without_robot["robot"] + 2000, (with_robot, without_robot)
    toggle("Show robot")
    # candidates and plots, the camera following the TCP (the candidates are a few cm long)
    toggle("Follow the TCP")
    least = {"chosen candidate": 30, "SMD line": 100, "SMD threshold": 10, "chosen CQR bound": 50}
    shot, shown = eventually(page, drawn, lambda d: all(d[k] > n for k, n in least.items()))
    for folder in artifacts:
        (folder / "panel-during-trial.png").write_bytes(shot)
    assert all(shown[k] > n for k, n in least.items()), shown
    widths = page.locator("img").evaluate_all("els => els.map(e => e.naturalWidth)")
    assert 256 in widths  # scene | wrist side by side, 128 px each
    assert "zone" in page.locator("#reconvla-status").inner_text()
    assert page.get_by_text("Task", exact=True).count() == 1  # `run --panel` offers the run settings
    page.close()


def object_geoms(nodes: dict, name: str) -> list[str]:
    """The page's primitives of twin object ``name`` (its frame's children)."""
    return [k for k in nodes if k.startswith(f"/twin/objects/{name}/")]


def test_the_3d_view_holds_the_twins_table_and_objects_and_they_follow_the_sim(browser, serve, still_cell,
                                                                               artifacts):
    """The scene the arm acts in, as the page holds it (the viser messages the browser
    received, replayed): the twin's table and every object where the twin has them, with their
    shapes and sizes, for a page that connects after the run began (``--panel-autostart``);
    an object the simulation moves moves in the view, the table stays."""
    s = serve(cfg=still_cell, max_steps=100_000)
    s.panel.start_run_now(RunSettings(k=4))
    s.wait(lambda: len(s.records) >= 3, what="3 steps")
    twin = s.channel.trial_view.scene
    page = browser.new_page()
    seen = ReceivedScene(page)
    connect(page, s)

    def at(nodes, name, pos, tol_m=2e-3):  # every primitive of the object at its simulated place
        geoms = object_geoms(nodes, name)
        return bool(geoms) and all(np.abs(seen.world_pose(g, nodes)[0] - pos).max() < tol_m for g in geoms)

    poses = {n: twin.object_pose(n) for n in twin.object_names}
    nodes = seen.wait_for(lambda n: all(at(n, name, pos) for name, (pos, _) in poses.items()))
    m = twin.model
    table = m.geom("table")
    tables = [k for k in nodes if k.startswith("/twin/table/")]
    assert len(tables) == 1, f"the page holds no table (or several): {sorted(nodes)}"
    table_node = tables[0]
    assert nodes[table_node]["type"] == "BoxMessage"
    assert nodes[table_node]["props"]["dimensions"] == pytest.approx(2 * table.size)
    assert seen.world_pose(table_node, nodes)[0] == pytest.approx(table.pos, abs=1e-6)
    for name, (pos, quat) in poses.items():
        entry, geoms = catalogue_entry(name), object_geoms(nodes, name)
        assert len(geoms) == 1, f"the page holds no {name} (or several primitives): {sorted(nodes)}"
        geom = geoms[0]
        props, (shown_pos, shown_quat) = nodes[geom]["props"], seen.world_pose(geom, nodes)
        assert nodes[geom]["type"] == {"box": "BoxMessage", "cylinder": "CylinderMessage"}[entry.shape]
        if entry.shape == "box":
            assert props["dimensions"] == pytest.approx(2 * np.asarray(entry.size))
        else:
            assert (props["radius"], props["height"]) == pytest.approx((entry.size[0], 2 * entry.size[1]))
        assert shown_pos == pytest.approx(pos, abs=2e-3), name
        assert abs(np.dot(shown_quat, quat)) == pytest.approx(1.0, abs=1e-4), name  # q and -q: one rotation
    # the simulation moves an object (teleported onto a free part of the table): the view follows
    name = twin.object_names[0]
    goal = np.array([0.65, 0.35, poses[name][0][2]])
    twin.set_object_pose(name, goal, poses[name][1])
    moved = seen.wait_for(lambda n: at(n, name, goal))
    assert at(moved, name, goal), (name, goal, [seen.world_pose(g, moved)[0] for g in object_geoms(moved, name)])
    assert seen.world_pose(table_node, moved)[0] == pytest.approx(table.pos, abs=1e-6)
    shot = page.screenshot()
    for folder in artifacts:
        (folder / "panel-twin-scene.png").write_bytes(shot)
    page.close()


def test_halt_stops_the_twin_within_one_control_period_and_resume_needs_confirmation(browser, serve, still_cell,
                                                                                       artifacts):
    s = serve(cfg=still_cell, max_steps=100_000)
    page = open_page(browser, s)
    stamps = {}
    request = s.channel.request

    def stamped(what):  # the twin's clock once the request is registered (it is set inside request)
        request(what)
        stamps[what] = s.channel.trial_view.scene.sim_time_s  # the scene view is the Twin

    s.channel.request = stamped
    s.panel.start_run_now(RunSettings(k=4))
    s.wait(lambda: len(s.records) >= 5, what="5 steps")
    page.get_by_role("button", name="Halt", exact=True).click()
    s.wait(lambda: s.channel.status == "halted", what="the halt")
    halt = s.events(rec.EVENT_OPERATOR_HALT)
    assert len(halt) == 1
    twin, dt_s = s.channel.trial_view.scene, 0.1
    # the twin moved for at most one decision period (its sim clock) after the loop had the request
    assert 0.0 <= halt[0].robot_time_s - stamps["halt"] <= dt_s + 1e-9
    pose, t_sim = twin.receive.getActualTCPPose(), twin.sim_time_s
    time.sleep(1.0)
    assert twin.receive.getActualTCPPose() == pose and twin.sim_time_s == t_sim  # nothing streamed
    assert halt[0].reported["tcp_pose_base"] == pytest.approx(pose, abs=1e-9)
    shot = page.screenshot()
    for folder in artifacts:
        (folder / "panel-after-halt.png").write_bytes(shot)
    # Resume asks first; Cancel leaves the loop halted, Confirm resumes it
    page.get_by_role("button", name="Resume", exact=True).click()
    page.get_by_role("button", name="Cancel", exact=True).click()
    time.sleep(0.5)
    assert s.channel.status == "halted"
    page.get_by_role("button", name="Resume", exact=True).click()
    page.get_by_role("button", name="Confirm resume", exact=True).click()
    n = len(s.records)
    s.wait(lambda: len(s.records) >= n + 3, what="steps after the resume")
    assert s.channel.status == "running"
    page.get_by_role("button", name="Abort", exact=True).click()
    assert s.panel.wait_for_run(30)
    summary = json.loads((s.out / "summary.json").read_text())
    assert summary["episodes"][0]["end_reason"] == "aborted by the operator"
    page.close()


def test_smd_halt_screenshot_and_label_lands_in_the_trial_record(browser, serve, cell, artifacts):
    # a tight SMD threshold: the drifting arm crosses it after a few seconds (SMD starts near 2)
    s = serve(max_steps=80, cfg=cell.replace("reliability", smd_threshold=3.0), label_trials=True)
    page = open_page(browser, s)
    s.panel.start_run_now(RunSettings(k=4))
    s.wait(lambda: s.channel.status == "halted", what="an SMD halt")
    assert s.events(rec.EVENT_SMD_HALT)
    expect(page.locator("#reconvla-status")).to_contain_text("Halted: SMD", timeout=TIMEOUT_MS)
    time.sleep(0.5)  # the plots' last update
    shot = page.screenshot()
    for folder in artifacts:
        (folder / "panel-smd-halt.png").write_bytes(shot)
    page.get_by_role("button", name="Abort", exact=True).click()
    s.wait(lambda: s.channel.status == "labelling", what="the label request")
    expect(page.get_by_text("waiting for your label")).to_be_visible(timeout=TIMEOUT_MS)
    field(page, "Note").fill("cup knocked over")
    field(page, "Outcome").click()
    page.get_by_role("option", name="failure", exact=True).click()
    page.get_by_role("button", name="Save label", exact=True).click()
    assert s.panel.wait_for_run(30)
    episode = json.loads(next((s.out / "episodes").glob("*/episode.json")).read_text())
    summary = json.loads((s.out / "summary.json").read_text())
    for record in (episode, summary["episodes"][0]):
        assert record["operator_label"]["success"] is False
        assert record["operator_label"]["note"] == "cup knocked over"
        assert record["halted_by_smd"] is True
    page.close()


def test_controls_without_the_token_are_refused(browser, serve, still_cell):
    s = serve(token=TOKEN, require_token=True, cfg=still_cell, max_steps=100_000)
    page = open_page(browser, s)
    page.get_by_role("button", name="Start", exact=True).click()
    page.get_by_text("Refused: start").wait_for(timeout=TIMEOUT_MS)
    time.sleep(0.5)
    assert s.channel.trial_view is None and not s.records  # nothing started
    s.panel.start_run_now(RunSettings(k=4))
    s.wait(lambda: len(s.records) >= 3, what="3 steps")
    page.get_by_role("button", name="Halt", exact=True).click()
    page.get_by_text("Refused: halt").wait_for(timeout=TIMEOUT_MS)
    n = len(s.records)
    s.wait(lambda: len(s.records) >= n + 3, what="steps after the refused halt")
    assert s.channel.status == "running" and not s.events(rec.EVENT_OPERATOR_HALT)
    assert [a for a, _ in s.panel.refusals] == ["start", "halt"]
    field(page, "Token").fill("wrong-token-000")
    page.get_by_role("button", name="Halt", exact=True).click()
    s.wait(lambda: len(s.panel.refusals) == 3, what="the wrong token's refusal")
    assert s.channel.status == "running" and s.panel.refusals[-1][0] == "halt"
    field(page, "Token").fill(TOKEN)
    page.get_by_role("button", name="Halt", exact=True).click()
    s.wait(lambda: s.channel.status == "halted", what="the halt with the token")
    page.close()


def test_the_loop_runs_its_episode_alike_with_a_page_connected_and_the_page_follows_it(browser, serve, still_cell):
    """With a page connected the loop completes every step of its episode with the same
    actions as without a page (sim clock, fixed seed: the panel changes nothing the loop
    does), and the page keeps receiving the arm while it runs: its TCP frame moves with the
    reported TCP and ends where the last step left it. How long a step takes with and without
    a page is measured by ``bench/panel.py`` (``docs/bench-panel.md``), not asserted here."""
    steps = 40
    s = serve(max_steps=steps, cfg=still_cell)

    def episode():
        first = len(s.records)
        s.panel.start_run_now(RunSettings(k=4, episodes=1, seed=3))
        return first

    first = episode()
    assert s.panel.wait_for_run(120), "the episode did not end"
    without = [r.action for r in s.records[first:]]
    page = browser.new_page()
    seen = ReceivedScene(page)
    connect(page, s)
    first = episode()
    shown = set()  # the page's TCP positions while the loop runs
    deadline = time.monotonic() + 120
    while not s.panel.wait_for_run(0) and time.monotonic() < deadline:
        page.wait_for_timeout(100)  # Playwright delivers the page's frames while it waits
        tcp = seen.snapshot().get("/tcp")
        if tcp is not None:
            shown.add(tuple(tcp["position"]))
    assert s.panel.wait_for_run(120) and s.panel.client_count == 1
    run = s.records[first:]
    assert len(run) == steps and [r.action for r in run] == without, "the loop ran differently with a page"
    assert len(shown) >= 4, f"the page's TCP moved {len(shown)} times in {steps} steps"
    last = np.asarray(run[-1].reported["tcp_pose_base"][:3])
    nodes = seen.wait_for(lambda n: np.abs(n["/tcp"]["position"] - last).max() < 1e-9, timeout_s=10.0)
    assert nodes["/tcp"]["position"] == pytest.approx(last, abs=1e-9)
    page.close()


def test_campaign_panel_shows_progress_and_runs_the_spec(browser, tmp_path):
    """``reconvla-ur5 campaign --panel`` as an operator starts it: the spec sets the cells, so
    the run settings are hidden; Start runs the campaign; the page shows trial i of N, the cell
    and the next set-up; the command exits when the campaign is complete (``--panel-exit``)."""
    import re
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    spec = tmp_path / "panel.toml"
    spec.write_text(f'''name = "panel"
experiment = "selection"
seed = 5
trials = 2
config = "{repo / 'configs' / 'sim.toml'}"
k = 3
max_steps = 25

[grid]
task = ["wipes_near_red_cup"]
mode = ["cqr"]
smd_gate = [false]

[overrides.loop]
decision_timeout_s = 120.0
''')
    port, out = free_port(), tmp_path / "campaign"
    proc = subprocess.Popen([sys.executable, "-m", "reconvla_ur5.cli", "campaign", "--spec", str(spec), "--out", str(out),
                             "--quiet", "--panel", "--panel-port", str(port), "--panel-exit"],
                            cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = iter(proc.stdout.readline, "")  # viser's banner, then ours
        assert f"operator panel: http://127.0.0.1:{port}\n" in lines, "the command ended without serving"
        page = browser.new_page()
        page.goto(f"http://127.0.0.1:{port}/?fixedDpr=0.5")
        page.get_by_role("button", name="Start", exact=True).wait_for(timeout=TIMEOUT_MS)
        expect(page.get_by_text("none yet")).to_be_visible(timeout=TIMEOUT_MS)
        assert page.get_by_text("Task", exact=True).count() == 0  # the spec decides the cells
        page.get_by_role("button", name="Start", exact=True).click()
        progress = page.get_by_text(re.compile(r"Trial [12] of 2"))
        expect(progress).to_be_visible(timeout=TIMEOUT_MS)
        expect(page.get_by_text("cell: wipes_near_red_cup / standard / cqr (K=3)")).to_be_visible(timeout=TIMEOUT_MS)
        output, _ = proc.communicate(timeout=240)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, output
    rows = sorted((out / "results").rglob("*.json"))
    assert [p.name for p in rows] == ["0000.json", "0001.json"]
    assert all(json.loads(p.read_text())["steps"] >= 1 for p in rows)
    page.close()
