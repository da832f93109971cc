"""Start a twin-server in a subprocess for tests and benchmarks, bounded in time.

::

    from support.twin_server import start_twin_server

    with start_twin_server("127.0.0.2") as server:       # waits until its ports answer
        subprocess.run([..., "--host", server.host], timeout=30)

    host = free_loopback_host()   # a random 127.x address whose ports are free now

    with serve_in_process(host) as twin:                  # the server in this process's threads
        with InteractiveClient("teach", host) as client:  # a scenario that waits at its steps
            client.wait("teaching"); twin.apply_external_wrench(...); client.go()
        result = client.result

Each subprocess server is its own process (its own twin, physics thread and GIL), listening on
29999 / 30003 / 30004 of its 127.x address (and 63352 with ``extra_args=("--gripper",)``),
so several run side by side on different addresses. On leaving the block the process gets
SIGTERM, then SIGKILL after 5 s. ``serve_in_process`` runs the same server class in threads of
the test's process instead, so that the test holds its twin (to push the arm); ur_rtde's
clients must then run in a subprocess (their constructors wait for the first data package
holding the interpreter lock, which the in-process server needs to send it).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import selectors
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Self

from reconvla_ur5.robot import ur5
from reconvla_ur5.twin.server import READY_LINE
from reconvla_ur5.twin.server.net import loopback_host

RTDE_CLIENTS = Path(__file__).with_name("rtde_clients.py")


def client_command(scenario: str, host: str, *args: str) -> list[str]:
    """The command line of one ``rtde_clients.py`` scenario against ``host`` (a subprocess of
    its own, as a separate ur_rtde program would be)."""
    return [sys.executable, str(RTDE_CLIENTS), scenario, "--host", host, *args]


SERVER_PORTS = (29999, 30003, 30004, 63352)  # 63352: the gripper, with --gripper


def free_loopback_host(rng: random.Random | None = None, tries: int = 50) -> str:
    """A random 127.x.y.z address whose three controller ports are free right now, so test
    runs of several people on one machine do not collide."""
    rng = rng or random.Random()
    for _ in range(tries):
        host = f"127.{rng.randint(100, 254)}.{rng.randint(0, 254)}.{rng.randint(1, 254)}"
        socks = []
        try:
            for port in SERVER_PORTS:
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(sock)
                sock.bind((host, port))
            return host
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise RuntimeError(f"no free 127.x address for ports {SERVER_PORTS} after {tries} tries")


@dataclass
class ServerProcess:
    """A running twin-server: its address, its process and the output it printed so far."""

    host: str
    process: subprocess.Popen
    output: list[str]


@contextlib.contextmanager
def start_twin_server(host: str, *, series: str = "e", unlock_delay_s: float = 5.0,
                      extra_args: tuple[str, ...] = (), ready_timeout_s: float = 60.0) -> Iterator[ServerProcess]:
    """Run ``reconvla-ur5 twin-server --host HOST`` until the block ends.

    Raises ``RuntimeError`` (with the server's output) if it exits or does not print its
    ready line within ``ready_timeout_s`` (building the MuJoCo scene takes a few seconds).
    """
    loopback_host(host)
    cmd = [sys.executable, "-m", "reconvla_ur5.cli", "twin-server", "--host", host, "--series", series,
           "--unlock-delay-s", str(unlock_delay_s), *extra_args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("MUJOCO_GL", "egl")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    server = ServerProcess(host, proc, [])
    try:
        _wait_ready(server, ready_timeout_s)
        yield server
    finally:
        stop_process(proc)


def _wait_ready(server: ServerProcess, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    sel = selectors.DefaultSelector()
    sel.register(server.process.stdout, selectors.EVENT_READ)
    try:
        while time.monotonic() < deadline:
            if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                continue
            line = server.process.stdout.readline()
            if not line:
                break  # the server exited
            server.output.append(line.rstrip("\n"))
            if line.startswith(READY_LINE):
                # Keep draining: a full pipe would block the server on its next log line.
                threading.Thread(target=_drain, args=(server,), daemon=True).start()
                return
    finally:
        sel.close()
    stop_process(server.process)
    raise RuntimeError(f"twin-server on {server.host} did not become ready within {timeout_s:.0f} s "
                       f"(exit code {server.process.returncode}); output:\n" + "\n".join(server.output))


def _drain(server: ServerProcess) -> None:
    try:
        for line in server.process.stdout:
            server.output.append(line.rstrip("\n"))
    except (OSError, ValueError):
        pass  # closed by stop_process


def stop_process(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 5 s; the pipe closed (a server subprocess of a test)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
    if proc.stdout is not None:
        proc.stdout.close()


@contextlib.contextmanager
def serve_in_process(host: str, *, series: str = "cb", unlock_delay_s: float = 1.0,
                     gripper: bool = True) -> Iterator:
    """The twin-server's own classes on ``host`` in this process: a wall-clock twin (yielded;
    its methods take its lock, so the test may push its arm while clients drive it) behind
    ``TwinServer``. Closed, and its ports released, on leaving the block."""
    from reconvla_ur5.twin.server.server import TwinServer
    from reconvla_ur5.twin.twin import Twin

    loopback_host(host)
    with (Twin(clock="wall", control_rate_hz=ur5.CONTROL_RATE_HZ[series]) as twin,
          TwinServer(twin, host=host, series=series, unlock_delay_s=unlock_delay_s, gripper=gripper)):
        yield twin


class InteractiveClient:
    """One interactive ``rtde_clients.py`` scenario in a subprocess: :meth:`wait` for its next
    step (its ``{"pause": step}`` line), act, :meth:`go` on; ``result`` is its final JSON object
    once the block ends. Every wait is bounded; on leaving the block the process is stopped."""

    def __init__(self, scenario: str, host: str, *args: str, timeout_s: float = 30.0):
        self.timeout_s = timeout_s
        self.result: dict | None = None
        self.output: list[str] = []
        self.process = subprocess.Popen(client_command(scenario, host, *args), stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def _next_object(self) -> dict:
        """The next JSON object the client prints (ur_rtde's own messages in between are kept)."""
        deadline = time.monotonic() + self.timeout_s
        with selectors.DefaultSelector() as sel:
            sel.register(self.process.stdout, selectors.EVENT_READ)
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(timeout=left):
                    raise TimeoutError(f"client silent for {self.timeout_s:.0f} s; output:\n" + "\n".join(self.output))
                line = self.process.stdout.readline()
                if not line:
                    raise RuntimeError(f"client exited ({self.process.wait()}); output:\n" + "\n".join(self.output))
                self.output.append(line.rstrip("\n"))
                if line.startswith("{"):
                    return json.loads(line)

    def wait(self, step: str) -> None:
        got = self._next_object()
        if got.get("pause") != step:
            raise AssertionError(f"expected the client at {step!r}, got {got}; output:\n" + "\n".join(self.output))

    def go(self) -> None:
        self.process.stdin.write("\n")
        self.process.stdin.flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        try:
            if exc_type is None:
                self.result = self._next_object()
                if self.process.wait(timeout=self.timeout_s) != 0:
                    raise RuntimeError("client failed; output:\n" + "\n".join(self.output))
        finally:
            if self.process.stdin is not None:
                self.process.stdin.close()
            stop_process(self.process)
