"""The 3-D scene a browser page holds, rebuilt from the viser messages its websocket received.

viser's client builds its scene tree from the messages the server sends (create a node by
name, set its position or orientation, remove it); replaying the same messages, as Playwright
saw them arrive in the real browser, gives the scene the page shows. Wire format: viser's
``infra._infra._message_producer`` (two little-endian uint64 sizes, zstd-compressed msgpack
``{"messages": [...]}``, then raw array buffers, which no node used here needs).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation


def decode_frame(payload: bytes) -> list[dict]:
    """The messages of one viser websocket frame (server → browser)."""
    import msgspec
    import zstandard

    size, compressed = (int.from_bytes(payload[i:i + 8], "little") for i in (0, 8))
    inner = zstandard.ZstdDecompressor().decompress(payload[16:16 + compressed], max_output_size=size)
    return msgspec.msgpack.decode(inner)["messages"]


class ReceivedScene:
    """Listens to ``page``'s websockets from now on (attach before ``page.goto``): ``nodes``
    maps each scene node's name to ``{"type", "props", "position", "wxyz"}`` (pose in its
    parent's frame), as the page holds it. Playwright's sync API delivers the frames only while
    one of its calls waits, so read it through :meth:`wait_for` (or after a Playwright call)."""

    def __init__(self, page):
        self.nodes: dict[str, dict] = {}
        self.frames = 0
        self._page = page
        page.on("websocket", lambda ws: ws.on("framereceived", self._received))

    def _received(self, payload) -> None:
        if isinstance(payload, str):  # viser sends binary frames only
            return
        self.frames += 1
        for m in decode_frame(payload):
            self._apply(m)

    def _apply(self, m: dict) -> None:
        kind, name = m.get("type", ""), m.get("name")
        if name is None or m.get("owner", ""):  # not a scene message, or one browser's own node
            return
        if kind == "RemoveSceneNodeMessage":  # the server sends one per descendant
            self.nodes.pop(name, None)
        elif kind == "SetPositionMessage":
            self.nodes.setdefault(name, _node(None, {}))["position"] = np.asarray(m["position"], dtype=float)
        elif kind == "SetOrientationMessage":
            self.nodes.setdefault(name, _node(None, {}))["wxyz"] = np.asarray(m["wxyz"], dtype=float)
        elif "props" in m:  # created at its parent's origin; re-created, it keeps its pose (as viser's client)
            old = self.nodes.get(name)
            self.nodes[name] = _node(kind, m["props"]) | ({} if old is None else
                                                          {"position": old["position"], "wxyz": old["wxyz"]})

    def snapshot(self) -> dict[str, dict]:
        return {k: dict(v) for k, v in self.nodes.items()}

    def wait_for(self, predicate, timeout_s: float = 30.0) -> dict[str, dict]:
        """The nodes once ``predicate(nodes)`` holds (frames delivered meanwhile), or when
        ``timeout_s`` has passed: the caller asserts on what it gets."""
        deadline = time.monotonic() + timeout_s
        while True:
            nodes = self.snapshot()
            if predicate(nodes) or time.monotonic() > deadline:
                return nodes
            self._page.wait_for_timeout(200)

    def world_pose(self, name: str, nodes: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``name``'s ``(position, wxyz)`` in the scene's root frame (its ancestors composed)."""
        nodes = self.snapshot() if nodes is None else nodes
        parts = name.strip("/").split("/")
        position, rotation = np.zeros(3), Rotation.identity()
        for i in range(1, len(parts) + 1):
            node = nodes.get("/" + "/".join(parts[:i]))
            if node is None:  # an implicit ancestor: the identity
                continue
            w, x, y, z = node["wxyz"]
            position = position + rotation.apply(node["position"])
            rotation = rotation * Rotation.from_quat([x, y, z, w])
        x, y, z, w = rotation.as_quat()
        return position, np.array([w, x, y, z])


def _node(kind: str | None, props: dict) -> dict:
    return {"type": kind, "props": props, "position": np.zeros(3), "wxyz": np.array([1.0, 0.0, 0.0, 0.0])}
