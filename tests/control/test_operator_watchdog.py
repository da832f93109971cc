"""The operator channel's hand-over and the watchdog's expiry, across real threads."""

import threading
import time

import pytest

from reconvla_ur5.control.operator import Answer, LoopStatus, OperatorChannel, Request, read_stdin_commands
from reconvla_ur5.control.watchdog import Watchdog


def test_resume_and_abort_from_another_thread():
    ch = OperatorChannel()
    threading.Timer(0.05, ch.resume).start()
    assert ch.wait_for_decision("smd", timeout_s=5) == Answer.RESUME and ch.status == LoopStatus.RUNNING
    threading.Timer(0.05, ch.abort).start()
    assert ch.wait_for_decision("smd", timeout_s=5) == Answer.ABORT and ch.status == LoopStatus.DONE
    t0 = time.monotonic()
    assert ch.wait_for_decision("smd", timeout_s=0.1) == Answer.TIMEOUT
    assert time.monotonic() - t0 >= 0.1 and ch.halt_reason == "smd"


def test_stdin_lines_become_commands_and_early_ones_do_not_count():
    ch = OperatorChannel()

    def lines():
        yield "r\n"  # before any halt: must not pre-answer the next one
        while ch.status != "halted":
            time.sleep(0.01)
        yield "nothing\n"
        yield "abort\n"

    read_stdin_commands(ch, lines())
    time.sleep(0.05)
    assert ch.wait_for_decision("x", timeout_s=5) == Answer.ABORT


def test_requests_are_typed_stop_motion_at_once_and_are_taken_once():
    ch, stops = OperatorChannel(), []
    ch.stop_motion = lambda: stops.append(1)
    with pytest.raises(ValueError, match=r"expected one of \('halt', 'pause', 'abort'\), got 'jump'"):
        ch.request("jump")
    ch.set_status(LoopStatus.RUNNING)
    ch.request("pause")  # the panel's action string names the request
    assert stops == [1] and ch.take_request() is Request.PAUSE and ch.take_request() is None
    ch.request(Request.HALT)
    ch.set_status(LoopStatus.RUNNING)  # a new episode: a request made before it does not count
    assert ch.take_request() is None


def test_while_halted_only_an_abort_request_answers_the_wait():
    ch = OperatorChannel()

    def requests():
        while ch.status != LoopStatus.HALTED:
            time.sleep(0.01)
        ch.request(Request.HALT)  # already stopped: nothing to do
        ch.abort_run()

    threading.Thread(target=requests, daemon=True).start()
    assert ch.wait_for_decision("operator halt", timeout_s=5) == Answer.ABORT
    assert ch.run_aborted and ch.take_request() is None


def test_publish_reaches_subscribers():
    ch = OperatorChannel()
    seen = []
    ch.subscribe(seen.append)
    ch.publish("record")
    assert seen == ["record"] and ch.latest == "record"


def test_watchdog_fires_once_when_not_kicked_and_not_while_paused():
    fired = []
    wd = Watchdog(1.0, lambda: fired.append(time.monotonic())).start()
    try:
        time.sleep(1.3)
        assert fired == []  # paused until the first kick
        wd.kick()
        for _ in range(5):
            time.sleep(0.05)
            wd.kick()
        assert fired == []
        wd.pause()
        time.sleep(1.3)
        assert fired == []  # an operator wait is not a stall
        wd.kick()
        kicked = time.monotonic()
        deadline = kicked + 10.0
        while not fired and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(fired) == 1 and wd.expired and wd.expired_after_s > 1.0 and fired[0] - kicked >= 1.0
        time.sleep(0.3)
        assert len(fired) == 1  # once
    finally:
        wd.stop()
