"""The page process cannot hold up the loop: frozen (a browser or page that stops reading)
or killed, the loop's steps go on at their pace. No browser needed: the page process's
snapshot pipe fills within a second once it stops reading."""

import os
import signal
import time

from reconvla_ur5.control.operator import OperatorChannel
from reconvla_ur5.control.episode import run_episodes
from reconvla_ur5.panel.protocol import RunSettings
from reconvla_ur5.panel.server import Panel


def _serve(cfg, out):
    channel, stamps = OperatorChannel(), []
    channel.subscribe(lambda r: stamps.append(time.monotonic()))

    def start_run(s: RunSettings):
        run_episodes(cfg.replace("reliability", k=s.k), task_name=s.task, condition=s.condition, episodes=1,
                     seed=s.seed, out=out, max_steps=100_000, operator=channel)

    panel = Panel(channel, settings=RunSettings(k=4), start_run=start_run, port=0).start()
    panel.start_run_now(RunSettings(k=4))
    return panel, stamps


def _steps_in(stamps, seconds: float) -> int:
    start = len(stamps)
    time.sleep(seconds)
    return len(stamps) - start


def _wait_for(predicate, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_a_frozen_page_process_does_not_hold_up_the_loop(still_cell, tmp_path):
    panel, stamps = _serve(still_cell, tmp_path / "out")
    try:
        _wait_for(lambda: len(stamps) >= 10)
        before = _steps_in(stamps, 4.0)
        os.kill(panel._process.pid, signal.SIGSTOP)  # stops reading: the pipe fills, the sender waits
        try:
            frozen = _steps_in(stamps, 4.0)
        finally:
            os.kill(panel._process.pid, signal.SIGCONT)
        after = _steps_in(stamps, 2.0)
        # a loop held up by the panel would make no step at all while the page is frozen
        assert before > 10 and frozen >= 0.5 * before and after > 0, (before, frozen, after)
        assert panel.channel.status == "running" and panel._process.is_alive()
    finally:
        panel.stop()
        assert panel.wait_for_run(30)


def test_a_killed_page_process_leaves_the_loop_running(still_cell, tmp_path, caplog):
    panel, stamps = _serve(still_cell, tmp_path / "out")
    try:
        _wait_for(lambda: len(stamps) >= 10)
        os.kill(panel._process.pid, signal.SIGKILL)
        panel._process.join(10)
        _wait_for(lambda: "the page process ended" in caplog.text)
        n = len(stamps)
        _wait_for(lambda: len(stamps) >= n + 10)
        assert panel.channel.status == "running"
    finally:
        panel.stop()
        assert panel.wait_for_run(30)
