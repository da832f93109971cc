"""A policy served over websockets: the GPU host's half of the remote split (openpi's shape).

One :class:`PolicyServer` holds one loaded policy and serves ``sample`` to each connected
robot (a connection per robot; decisions are serialised, the model is one). The handshake:
the client's ``hello`` (protocol, token) is answered with the policy's :class:`Metadata`, or
with an error and a close. A malformed message gets an ``error`` reply and the connection
goes on; a policy that raises gets an ``error`` reply for that decision and the server goes
on serving. Loopback by default; any other bind address needs a token
(:func:`reconvla_ur5.access.require_token_for`, the panel's rule too).
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from pathlib import Path

import numpy as np

from reconvla_ur5.access import require_token_for, token_matches
from reconvla_ur5.conventions import ACTION_DIM, STATE_DIM
from reconvla_ur5.policy.noise import STATE_BYTES, SeededNoise
from reconvla_ur5.policy.protocol import Observation
from reconvla_ur5.policy.remote.wire import (
    DEFAULT_MAX_MESSAGE_BYTES,
    PROTOCOL,
    Metadata,
    WireError,
    field,
    pack,
    unpack,
)

log = logging.getLogger(__name__)
MAX_K = 256
GENERATOR_STATE_BYTES = STATE_BYTES


def checkpoint_sha256(folder: Path) -> str:
    """sha256 over the checkpoint's weight files (``*.safetensors``, by name)."""
    h = hashlib.sha256()
    files = sorted(Path(folder).glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"{folder}: no *.safetensors weights to identify the checkpoint by")
    for f in files:
        h.update(f.name.encode())
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def policy_metadata(policy, kind: str, checkpoint: Path) -> Metadata:
    config = getattr(policy, "config", None)
    cameras = getattr(policy, "cameras", None) or getattr(config, "cameras")
    return Metadata(kind=kind, checkpoint_sha256=checkpoint_sha256(checkpoint), cameras=tuple(cameras),
                    image_size=getattr(config, "image_size", None), state_dim=STATE_DIM, action_dim=ACTION_DIM,
                    chunk_size=int(policy.chunk_size), latent_dim=int(policy.latent_dim))


def _observation(msg: dict, cameras: tuple[str, ...]) -> Observation:
    obs = field(msg, "observation", dict, "a map")
    images = field(obs, "images", dict, "a map of camera name to frame")
    missing = [c for c in cameras if c not in images]
    if missing:
        raise WireError(f"sample: observation.images lacks camera(s) {missing}; the policy reads {list(cameras)}")
    for name in cameras:
        img = images[name]
        if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
            raise WireError(f"sample: observation.images.{name} must be an (H, W, 3) uint8 array")
    state = obs.get("state")
    if not (isinstance(state, np.ndarray) and state.shape == (STATE_DIM,) and np.all(np.isfinite(state))):
        raise WireError(f"sample: observation.state must be {STATE_DIM} finite numbers")
    # decoded arrays are read-only views of the message: copy, a policy may write to its inputs
    return Observation(images={c: images[c].copy() for c in cameras}, state=state.astype(np.float64),
                       instruction=field(obs, "instruction", str, "a string"),
                       stamp_s=float(obs.get("stamp_s") or 0.0))


class PolicyServer:
    """Serve ``policy`` on ``host:port`` until :meth:`stop` (``port`` 0: any free port)."""

    def __init__(self, policy, metadata: Metadata, host: str = "127.0.0.1", port: int = 8765, *,
                 token: str | None = None, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        from websockets.sync.server import serve

        require_token_for(host, token, what="policy server", flag="--token", noun="a client token")
        self.policy, self.metadata, self.token = policy, metadata, token
        self._lock = threading.Lock()  # one model: decisions of several robots take turns
        self._connections: set = set()
        self._server = serve(self._handle, host, port, max_size=max_message_bytes, compression=None)
        self.host, self.port = self._server.socket.getsockname()[:2]
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)

    def start(self) -> "PolicyServer":
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop accepting, close every connection (its robot sees the server gone), join."""
        self._server.shutdown()
        for ws in list(self._connections):
            ws.close(code=1001, reason="server stopping")
        self._thread.join(timeout=5.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ one connection
    def _handle(self, ws) -> None:
        peer = ws.remote_address
        self._connections.add(ws)
        try:
            if not self._handshake(ws):
                return
            for payload in ws:
                ws.send(pack(self._answer(payload)))
        except Exception as err:  # a connection's end, however abrupt, must not end the server
            log.info("policy-server: connection %s ended: %s", peer, err)
        finally:
            self._connections.discard(ws)

    def _handshake(self, ws) -> bool:
        try:
            hello = unpack(ws.recv(timeout=10.0))
            if hello["type"] != "hello":
                raise WireError(f"expected 'hello' first, got {hello['type']!r}")
            if hello.get("protocol") != PROTOCOL:
                raise WireError(f"protocol {hello.get('protocol')!r} not served (this server speaks {PROTOCOL})")
            if self.token is not None and not token_matches(hello.get("token") if isinstance(hello.get("token"), str)
                                                            else None, self.token):
                raise WireError("wrong or missing token")
        except (WireError, TimeoutError) as err:
            log.warning("policy-server: refused %s: %s", ws.remote_address, err)
            ws.send(pack({"type": "error", "id": None, "error": f"refused: {err}"}))
            ws.close(code=1008, reason="refused")
            return False
        ws.send(pack(self.metadata.to_wire()))
        return True

    def _answer(self, payload) -> dict:
        t0 = time.perf_counter()
        msg_id = None
        try:
            msg = unpack(payload)
            msg_id = msg.get("id")
            if msg["type"] == "reset":
                with self._lock:
                    self.policy.reset()
                return {"type": "ok", "id": msg_id}
            if msg["type"] != "sample":
                raise WireError(f"unknown message type {msg['type']!r} (sample, reset)")
            return self._sample(msg, t0)
        except WireError as err:
            return {"type": "error", "id": msg_id, "error": str(err)}
        except Exception as err:  # the policy's own failure: this decision fails, the server serves on
            log.exception("policy-server: sample failed")
            return {"type": "error", "id": msg_id, "error": f"policy raised {type(err).__name__}: {err}"}

    def _sample(self, msg: dict, t0: float) -> dict:
        k = field(msg, "k", int, "an integer")
        if not 1 <= k <= MAX_K:
            raise WireError(f"sample: k must be in 1..{MAX_K}, got {k}")
        steps = field(msg, "latent_steps", int, "an integer")
        if not 1 <= steps <= self.metadata.chunk_size:
            raise WireError(f"sample: latent_steps must be in 1..{self.metadata.chunk_size}, got {steps}")
        state = field(msg, "generator_state", bytes, "bytes")
        if len(state) != GENERATOR_STATE_BYTES:
            raise WireError(f"sample: generator_state must be {GENERATOR_STATE_BYTES} bytes, got {len(state)}")
        obs = _observation(msg, self.metadata.cameras)
        generator = SeededNoise(0)  # the loop's kind, so a remote decision draws what a local one does
        try:
            generator.set_torch_state(state)
        except ValueError as err:
            raise WireError(f"sample: generator_state is not a torch CPU generator state ({err})") from None
        t1 = time.perf_counter()
        with self._lock:
            cands = self.policy.sample(obs, k, generator)
        t2 = time.perf_counter()
        reply = {"type": "candidates", "id": msg.get("id"),
                 "actions": np.asarray(cands.actions, dtype=np.float32),
                 "latents": np.ascontiguousarray(np.asarray(cands.latents, dtype=np.float32)[:, :steps]),
                 "generator_state": generator.torch_state(),
                 "timings_s": {**{k_: float(v) for k_, v in cands.timings_s.items()}, "server_decode": t1 - t0}}
        t3 = time.perf_counter()
        # server_total ends before the reply's msgpack framing: the client counts that as network
        reply["timings_s"].update(server_encode=t3 - t2, server_total=t3 - t0)
        return reply
