"""Sockets shared by the three servers: loopback-only listeners and non-blocking connections.

Every listener binds one 127.x address (several twins run side by side on 127.0.0.2,
127.0.0.3, …) and never any other address. Every accepted socket gets TCP_NODELAY: without it
Nagle's algorithm holds each small reply for the peer's delayed ACK (≈40 ms per command).
"""

from __future__ import annotations

import ipaddress
import logging
import select
import socket
import threading
from typing import Callable

log = logging.getLogger(__name__)

# A stream package that cannot be written at once is dropped rather than queued beyond this:
# ur_rtde keeps only the newest package anyway, and a stalled reader must not stall the tick.
MAX_PENDING_BYTES = 64 * 1024


def loopback_host(host: str) -> str:
    """``host`` if it is an IPv4 loopback address (127.0.0.0/8), else ``ValueError``."""
    try:
        addr = ipaddress.ip_address(host)
    except ValueError as exc:
        raise ValueError(f"--host: expected a loopback IPv4 address 127.x.x.x, got {host!r}") from exc
    if addr.version != 4 or not addr.is_loopback:
        raise ValueError(f"--host: expected a loopback IPv4 address 127.x.x.x, got {host!r} "
                         "(the twin never listens outside the machine)")
    return host


class Connection:
    """One accepted TCP connection, non-blocking underneath.

    ``send`` (replies) never drops bytes and may wait; ``offer`` (stream packages) never waits
    and drops the whole frame when the peer is not keeping up. Both keep frames whole.
    """

    def __init__(self, sock: socket.socket, peer):
        self.sock = sock
        self.peer = peer
        self.closed = False
        self._pending = bytearray()
        self._lock = threading.Lock()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)

    def _flush_locked(self) -> None:
        while self._pending:
            try:
                n = self.sock.send(self._pending)
            except BlockingIOError:
                return
            except OSError:
                self.close()
                return
            del self._pending[:n]

    def offer(self, data: bytes) -> bool:
        """Queue and try to write a stream frame without waiting; False if it was dropped
        (also while a reply to this client is waiting for it to read)."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            if self.closed:
                return False
            if len(self._pending) > MAX_PENDING_BYTES:
                self._flush_locked()
                return False
            self._pending += data
            self._flush_locked()
            return True
        finally:
            self._lock.release()

    def send(self, data: bytes, timeout_s: float = 5.0) -> None:
        """Write ``data`` completely (after anything already queued), waiting up to ``timeout_s``."""
        with self._lock:
            if self.closed:
                raise ConnectionError("connection closed")
            self._pending += data
            self._flush_locked()
            while self._pending and not self.closed:
                _, writable, _ = select.select([], [self.sock], [], timeout_s)
                if not writable:
                    self.close()
                    raise ConnectionError(f"{self.peer}: peer stopped reading for {timeout_s} s")
                self._flush_locked()
        if self.closed:
            raise ConnectionError("connection closed")

    def recv_exact(self, n: int, timeout_s: float | None = None) -> bytes:
        """Exactly ``n`` bytes; ``ConnectionError`` when the peer closes, ``TimeoutError`` after
        ``timeout_s`` without data."""
        out = bytearray()
        while len(out) < n:
            chunk = self.recv_some(n - len(out), timeout_s)
            if chunk is None:
                raise TimeoutError(f"{self.peer}: no data for {timeout_s} s")
            out += chunk
        return bytes(out)

    def recv_some(self, n: int, timeout_s: float | None = None) -> bytes | None:
        """Up to ``n`` bytes, ``None`` after ``timeout_s`` without data, ``ConnectionError`` on close."""
        while True:
            if self.closed:
                raise ConnectionError("connection closed")
            readable, _, _ = select.select([self.sock], [], [], timeout_s if timeout_s is not None else 0.5)
            if not readable:
                if timeout_s is not None:
                    return None
                continue
            try:
                chunk = self.sock.recv(n)
            except BlockingIOError:
                continue
            except OSError as exc:
                self.close()
                raise ConnectionError(str(exc)) from exc
            if not chunk:
                self.close()
                raise ConnectionError("peer closed the connection")
            return chunk

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


class Listener:
    """Accepts connections on ``host:port`` and runs ``handler(conn)`` in a thread per client."""

    def __init__(self, host: str, port: int, handler: Callable[[Connection], None], name: str):
        self.name = name
        self._handler = handler
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((loopback_host(host), port))
        except OSError as exc:
            self._sock.close()
            raise OSError(f"{name}: cannot listen on {host}:{port}: {exc.strerror}") from exc
        self._sock.listen(8)
        self.address = self._sock.getsockname()
        self._stop = threading.Event()
        self._conns: set[Connection] = set()
        self._conns_lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept_loop, name=f"{name}-accept", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self._sock], [], [], 0.2)
            if not readable:
                continue
            try:
                sock, peer = self._sock.accept()
            except OSError:
                continue
            conn = Connection(sock, peer)
            with self._conns_lock:
                self._conns.add(conn)
            threading.Thread(target=self._serve, args=(conn,), name=f"{self.name}-{peer[1]}",
                             daemon=True).start()

    def _serve(self, conn: Connection) -> None:
        try:
            self._handler(conn)
        except (ConnectionError, TimeoutError):
            pass
        except Exception:  # a handler bug must not take the listener down with it
            log.exception("%s: handler failed for %s", self.name, conn.peer)
        finally:
            conn.close()
            with self._conns_lock:
                self._conns.discard(conn)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()
        with self._conns_lock:
            conns = list(self._conns)
        for conn in conns:
            conn.close()
