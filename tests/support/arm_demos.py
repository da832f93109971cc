"""Demonstrations recorded as an operator records them on a UR5: ``reconvla-ur5 record-demos
--robot ur5 --host 127.x --teleop keyboard`` against ``twin-server --gripper``, its keys
written into the program's stdin (the keyboard device reads a pipe as it reads a terminal).

:func:`record_with_a_kill` makes the shared set of the tests: a first session saves one
episode and is killed (SIGKILL) in the middle of the next; a second session resumes the set
and saves three more (four: the fewest a CQR calibration splits into fit, early-stopping, calibration
and test episodes), then gets SIGINT with a fifth one open. What each step left is returned, for the tests to check.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from support.cells import recording_cell_files
from support.twin_server import start_twin_server

TASK = "tissue_box_farther_from_orange_cup"
HOLD_S = 1.0        # how long a motion key is held
REPEAT_S = 0.05     # a terminal's auto-repeat interval


@dataclass
class Recorder:
    """One ``record-demos`` program, its stderr lines collected by a thread."""

    process: subprocess.Popen
    lines: list[str] = field(default_factory=list)
    _new: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)

    @classmethod
    def start(cls, host: str, config: Path, out: Path, *extra: str, teleop: str = "keyboard") -> Recorder:
        cmd = [sys.executable, "-m", "reconvla_ur5.cli", "record-demos", "--robot", "ur5", "--host", host,
               "--config", str(config), "--teleop", teleop, "--task", TASK, "--out", str(out), *extra]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        rec = cls(subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                   text=True, env=env))
        threading.Thread(target=rec._read, daemon=True).start()
        return rec

    def _read(self) -> None:
        for line in self.process.stderr:
            self.lines.append(line.rstrip())
            self._new.put(line)

    def wait_for(self, text: str, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(text in line for line in self.lines):
            if self.process.poll() is not None and self._new.empty():
                raise AssertionError(f"record-demos exited ({self.process.returncode}) before {text!r}:\n"
                                     + "\n".join(self.lines[-30:]))
            if time.monotonic() > deadline:
                raise AssertionError(f"no {text!r} from record-demos within {timeout_s} s:\n" + "\n".join(self.lines[-30:]))
            try:
                self._new.get(timeout=0.1)
            except queue.Empty:
                pass

    def keys(self, text: str) -> None:
        self.process.stdin.write(text)
        self.process.stdin.flush()

    def hold(self, key: str, seconds: float = HOLD_S) -> None:
        for _ in range(round(seconds / REPEAT_S)):
            self.keys(key)
            time.sleep(REPEAT_S)

    def episode(self, key: str) -> None:
        """Start an episode, drive along ``key``, close the gripper, let go, stop (save)."""
        self.keys("\n")
        self.wait_for("recording")
        self.hold(key)
        self.keys(" ")
        time.sleep(0.6)
        self.keys("\n")

    def finish(self, timeout_s: float = 180.0) -> int:
        self.keys("\x1b")
        self.process.stdin.close()
        return self.process.wait(timeout=timeout_s)


@dataclass
class ArmDemos:
    root: Path                    # the set after both sessions
    killed_rc: int                # the first session's exit status (-SIGKILL)
    children: list[int]           # its child processes when it was killed (the save worker among them)
    lingering: list[int]          # those still running 10 s after the kill
    after_kill: int               # episodes readable right after the kill
    staging_after_kill: bool      # an unfinished copy beside the set (the open episode is not in it)
    resumed_rc: int               # the second session's exit status (SIGINT: 130)
    lines: list[str]              # both sessions' stderr


def record_with_a_kill(folder: Path) -> ArmDemos:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    host, config = recording_cell_files(folder)
    out = folder / "demos"
    with start_twin_server(host, series="cb", extra_args=("--gripper",)):
        first = Recorder.start(host, config, out)
        try:
            first.wait_for("ready:")
            first.episode("w")
            first.wait_for("saved episode 0")
            first.keys("\n")
            first.wait_for("recording")
            first.hold("a", 0.5)
            children = _children(first.process.pid)   # its save worker (and multiprocessing's tracker)
            first.process.send_signal(signal.SIGKILL)
            killed_rc = first.process.wait(timeout=30)
            lingering = _still_running(children, timeout_s=10.0)
        finally:
            if first.process.poll() is None:
                first.process.kill()
        after_kill = LeRobotDataset(f"local/{out.name}", root=out, video_backend="pyav").num_episodes
        staging = out.with_name(out.name + ".staging").exists()
        second = Recorder.start(host, config, out, "--resume")
        second.wait_for("ready:")
        second.episode("d")
        second.wait_for("saved episode 1")
        second.episode("s")
        second.wait_for("saved episode 2")
        second.episode("a")
        second.wait_for("saved episode 3")
        second.keys("\n")                     # a fifth episode, open when Ctrl-C comes
        second.wait_for("recording")
        second.hold("w", 0.3)
        second.process.send_signal(signal.SIGINT)
        resumed_rc = second.process.wait(timeout=120)
    return ArmDemos(out, killed_rc, children, lingering, after_kill, staging, resumed_rc, first.lines + second.lines)


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:   # ended meanwhile
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _still_running(pids: list[int], timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while True:
        alive = [p for p in pids if Path(f"/proc/{p}").exists()
                 and Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.1)
