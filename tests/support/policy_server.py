"""Run ``reconvla-ur5 serve-policy`` in a subprocess for tests, bounded in time.

::

    from support.policy_server import free_port, start_policy_server

    with start_policy_server(cell / "sim.toml", token="a-long-token") as server:   # waits for its ready line
        RemotePolicy(server.host, server.port, token="a-long-token")

    server = PolicyServerProcess(cfg)   # started, not yet ready: overlap its start-up with other work
    ...
    server.wait_ready()
    server.kill()                       # SIGKILL: the GPU host gone without a word
    server.restart()                    # a new process on the same port

The port is chosen before the process starts (a subprocess's ``--port 0`` would have to be
read back from its output): :func:`free_port` binds port 0 and releases it. The server runs
on the CPU (``CUDA_VISIBLE_DEVICES`` empty) so its decisions match an in-process policy's
bits. Leaving :func:`start_policy_server`'s block stops it: SIGTERM, then SIGKILL after 5 s.
"""

from __future__ import annotations

import contextlib
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

from reconvla_ur5.jobs.serve_policy import READY_LINE
from support.twin_server import stop_process


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


SERVE_POLICY = (sys.executable, "-m", "reconvla_ur5.cli", "serve-policy")


def serve_command(config: Path, host: str, port: int, token: str | None = None, *extra: str,
                  program: tuple[str, ...] = SERVE_POLICY) -> list[str]:
    """``program`` (``serve-policy`` unless given: ``support.faulty_policy_server``) with its flags."""
    cmd = [*program, "--config", str(config), "--host", host, "--port", str(port)]
    return cmd + (["--token", token] if token is not None else []) + list(extra)


class PolicyServerProcess:
    """A ``serve-policy`` subprocess on ``host:port``; started on construction."""

    def __init__(self, config: Path, *, host: str = "127.0.0.1", port: int | None = None, token: str | None = None,
                 extra_args: tuple[str, ...] = (), program: tuple[str, ...] = SERVE_POLICY):
        self.config, self.host, self.token, self.extra_args = Path(config), host, token, tuple(extra_args)
        self.program = tuple(program)
        self.port = free_port(host) if port is None else port
        self.output: list[str] = []
        self.process: subprocess.Popen | None = None
        self._spawn()

    @property
    def uri(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _spawn(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", CUDA_VISIBLE_DEVICES="")
        env.setdefault("MUJOCO_GL", "egl")
        self.output = []
        self.process = subprocess.Popen(serve_command(self.config, self.host, self.port, self.token, *self.extra_args,
                                                      program=self.program),
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)

    def wait_ready(self, timeout_s: float = 90.0) -> "PolicyServerProcess":
        """Block until the ready line; ``RuntimeError`` with the output if it exits or is late."""
        proc, deadline = self.process, time.monotonic() + timeout_s
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        try:
            while time.monotonic() < deadline:
                if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                    continue
                line = proc.stdout.readline()
                if not line:
                    break  # exited
                self.output.append(line.rstrip("\n"))
                if line.startswith(f"{READY_LINE} on ws://{self.host}:{self.port}"):
                    # keep draining: a full pipe would block the server on its next log line
                    threading.Thread(target=self._drain, args=(proc,), daemon=True).start()
                    return self
        finally:
            sel.close()
        self.stop()
        raise RuntimeError(f"serve-policy on {self.uri} not ready within {timeout_s:.0f} s (exit code "
                           f"{proc.returncode}); output:\n" + "\n".join(self.output))

    def _drain(self, proc: subprocess.Popen) -> None:
        try:
            for line in proc.stdout:
                self.output.append(line.rstrip("\n"))
        except (OSError, ValueError):
            pass  # closed by stop()

    def kill(self) -> None:
        """SIGKILL, and wait for the process to be gone (its sockets closed by the kernel)."""
        if self.process.poll() is None:
            os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=10.0)

    def restart(self, timeout_s: float = 90.0) -> "PolicyServerProcess":
        """A new process on the same port (after killing or stopping this one), ready."""
        self.stop()
        self._spawn()
        return self.wait_ready(timeout_s)

    def stop(self) -> None:
        if self.process is not None:
            stop_process(self.process)


@contextlib.contextmanager
def start_policy_server(config: Path, *, ready_timeout_s: float = 90.0, **kwargs) -> Iterator[PolicyServerProcess]:
    """``serve-policy`` for the block's duration, ready on entry (see :class:`PolicyServerProcess`)."""
    server = PolicyServerProcess(config, **kwargs)
    try:
        yield server.wait_ready(ready_timeout_s)
    finally:
        server.stop()
