"""A loopback TCP proxy that can stall or cut the link, for network faults between the loop
and a twin-server.

::

    from support.tcp_proxy import LoopbackProxy

    with LoopbackProxy(front_host, server.host) as proxy:   # front:PORT -> back:PORT for each port
        ... run --host front_host ...
        proxy.stall()    # nothing flows either way; connections stay open (a cable pulled)
        proxy.resume()   # held bytes go on, in order
        proxy.cut()      # every connection reset, new ones refused (a switch rebooted)

ur_rtde's constructors take no ports, so the proxy listens on the controller's own ports on a
second 127.x address. One thread per direction of each connection; a stalled pump holds the
bytes it read, and the kernel buffers hold the rest, so TCP's own flow control is what the
peers see.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
from typing import Self

from support.twin_server import SERVER_PORTS

CHUNK = 65536


class LoopbackProxy:
    """Forwards ``front_host:port`` to ``back_host:port`` for each of ``ports``."""

    def __init__(self, front_host: str, back_host: str, ports: tuple[int, ...] = SERVER_PORTS):
        self.front_host, self.back_host = front_host, back_host
        self._flowing = threading.Event()
        self._flowing.set()
        self._cut = False
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self._listeners = [socket.create_server((front_host, port)) for port in ports]
        for listener in self._listeners:
            threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stall(self) -> None:
        """Stop forwarding in both directions (connections stay up, nothing is lost)."""
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def cut(self) -> None:
        """Reset every connection (RST, as a peer that lost its state sends) and refuse new ones."""
        self._cut = True
        # close() alone releases nothing while a thread is blocked in accept / recv on the
        # socket (Linux): shutdown wakes it first; with SO_LINGER 0 the last close sends the RST.
        for listener in self._listeners:
            with contextlib.suppress(OSError):
                listener.shutdown(socket.SHUT_RDWR)
            listener.close()
        with self._lock:
            for sock in self._sockets:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    sock.shutdown(socket.SHUT_RD)
        self._flowing.set()  # let stalled pumps run into their shut sockets

    def close(self) -> None:
        self.cut()

    def _accept(self, listener: socket.socket) -> None:
        port = listener.getsockname()[1]
        with contextlib.suppress(OSError):  # the listener closed
            while True:
                front, _ = listener.accept()
                try:
                    back = socket.create_connection((self.back_host, port), timeout=2.0)
                    back.settimeout(None)
                except OSError:
                    front.close()
                    continue
                for sock in (front, back):
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as the controller's ports
                with self._lock:
                    if self._cut:
                        front.close(), back.close()
                        return
                    self._sockets += [front, back]
                threading.Thread(target=self._pump, args=(front, back), daemon=True).start()
                threading.Thread(target=self._pump, args=(back, front), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(CHUNK):
                self._flowing.wait()
                if self._cut:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (src, dst):  # one side gone: so is the other (FIN, or RST after a cut)
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RD if self._cut else socket.SHUT_RDWR)
            for sock in (src, dst):
                sock.close()
