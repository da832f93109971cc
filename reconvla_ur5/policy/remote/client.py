"""The robot PC's half of the remote split: a :class:`~reconvla_ur5.policy.protocol.Policy`
whose ``sample`` runs on a policy server (``reconvla-ur5 serve-policy``).

The loop, CQR and SMD do not change: ``sample`` returns the same :class:`Candidates` as the
policy in-process would — the caller's generator state travels to the server and back, so
the noise is the same draw — with the latents of the first ``latent_steps`` actions of each
chunk (the loop scores the first; π0's K = 10 full latents would be ≈ 2 MB per decision in
float32, the first action's 40 kB). ``timings_s`` adds ``encode`` (building and packing the
request), ``round_trip`` (send to receipt), ``network`` (round trip minus the server's time)
and ``decode`` (unpacking and checking the reply) to the server's.

Faults: a reply later than ``timeout_s`` raises :class:`PolicyTimeout` (the loop holds the
arm and asks again on a fresh connection, so a late reply never queues up); a server that is
gone raises :class:`PolicyUnavailable` after reconnecting with backoff for at most
``timeout_s`` within an episode, ``connect_timeout_s`` at its start (the loop ends the
episode); an error reply raises :class:`RemotePolicyError`.
"""

from __future__ import annotations

import time

import numpy as np
from websockets.protocol import State

from reconvla_ur5.conventions import ACTION_DIM, STATE_DIM
from reconvla_ur5.policy.noise import set_state_bytes, state_bytes
from reconvla_ur5.policy.protocol import (
    Candidates,
    Generator,
    Observation,
    PolicyTimeout,
)
from reconvla_ur5.policy.remote.wire import (
    DEFAULT_MAX_MESSAGE_BYTES,
    PROTOCOL,
    Metadata,
    WireError,
    pack,
    unpack,
)

BACKOFF_S = (0.05, 0.1, 0.2, 0.5, 1.0)


class PolicyUnavailable(RuntimeError):
    """The policy server cannot be reached (refused, closed, or gone mid-decision)."""


class RemotePolicyError(RuntimeError):
    """The server answered a decision with an error (the policy raised, or it refused the request)."""


class RemotePolicy:
    """A policy on ``ws://host:port``; connects (and checks the metadata) on construction."""

    def __init__(self, host: str, port: int, *, token: str | None = None, timeout_s: float = 2.0,
                 connect_timeout_s: float = 10.0, latent_steps: int = 1,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        self.uri, self.token, self.timeout_s = f"ws://{host}:{port}", token, float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.latent_steps, self.max_message_bytes = int(latent_steps), int(max_message_bytes)
        self._ws, self._next_id = None, 0
        self.metadata = self._connect(connect_timeout_s)
        self.chunk_size, self.latent_dim = self.metadata.chunk_size, self.metadata.latent_dim
        self.cameras = self.metadata.cameras
        if not 1 <= self.latent_steps <= self.chunk_size:
            self.close()
            raise ValueError(f"latent_steps: expected 1..{self.chunk_size} (the served chunk), got {latent_steps}")

    # ------------------------------------------------------------------ connection
    def _connect(self, budget_s: float) -> Metadata:
        """Open the connection, say hello, read the metadata; retries with backoff for
        ``budget_s``. A refusal by the server (token, protocol) is final: ``ValueError``."""
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        deadline, attempt, last = time.monotonic() + budget_s, 0, None
        while True:
            ws = None
            try:
                ws = connect(self.uri, open_timeout=max(0.1, deadline - time.monotonic()),
                             max_size=self.max_message_bytes, compression=None)
                ws.send(pack({"type": "hello", "protocol": PROTOCOL, "token": self.token}))
                reply = unpack(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
                if reply["type"] == "error":
                    ws.close()
                    raise ValueError(f"policy server {self.uri}: {reply.get('error')}")
                meta = Metadata.from_wire(reply)
                self._ws = ws
                return meta
            except (OSError, TimeoutError, ConnectionClosed, WireError) as err:
                last = err
                if ws is not None:  # opened, then failed the hello: do not leak it
                    ws.close()
            wait = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
            attempt += 1
            if time.monotonic() + wait > deadline:
                raise PolicyUnavailable(f"policy server {self.uri} unreachable: {type(last).__name__}: {last}")
            time.sleep(wait)

    def _ensure_connected(self, budget_s: float) -> None:
        lost = self._ws is not None and self._ws.protocol.state is not State.OPEN
        if lost:
            self._drop()  # the server closed it between calls: nothing was in flight
        if self._ws is not None:
            return
        try:
            meta = self._connect(budget_s)
        except PolicyUnavailable as err:
            raise PolicyUnavailable(f"policy server {self.uri} lost (closed by the server); {err}" if lost
                                    else str(err)) from None
        if meta != self.metadata:  # a restarted server must serve the same policy
            self.close()
            raise PolicyUnavailable(f"policy server {self.uri} now serves another policy "
                                    f"(sha256 {meta.checkpoint_sha256[:12]}, was {self.metadata.checkpoint_sha256[:12]})")

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # already gone
                pass
        self._ws = None

    def close(self) -> None:
        self._drop()

    # ------------------------------------------------------------------ requests
    def _call(self, message: dict, connect_budget_s: float) -> tuple[dict, dict]:
        """Send ``message`` with a fresh id and wait for its reply; ``(reply, timings s)`` with
        ``encode`` (packing), ``round_trip`` (send to receipt) and ``decode`` (unpacking).

        One request is in flight at a time: on a timeout the connection is dropped (the server
        finishes that decision for nobody), so late replies never queue up behind new ones."""
        from websockets.exceptions import ConnectionClosed

        self._ensure_connected(connect_budget_s)
        self._next_id += 1
        message["id"] = self._next_id
        t0 = time.perf_counter()
        payload = pack(message)
        t1 = time.perf_counter()
        try:
            self._ws.send(payload)
            raw = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            self._drop()
            raise PolicyTimeout(f"policy server {self.uri}: no reply within {self.timeout_s:.3f} s") from None
        except (ConnectionClosed, OSError) as err:
            self._drop()
            raise PolicyUnavailable(f"policy server {self.uri} lost: {type(err).__name__}: {err}") from None
        t2 = time.perf_counter()
        reply = unpack(raw)
        timings = {"encode": t1 - t0, "round_trip": t2 - t1, "decode": time.perf_counter() - t2}
        if reply.get("id") != self._next_id:
            self._drop()
            raise RemotePolicyError(f"policy server {self.uri}: reply to request {reply.get('id')!r}, "
                                    f"expected {self._next_id}")
        if reply["type"] == "error":
            raise RemotePolicyError(f"policy server {self.uri}: {reply.get('error')}")
        return reply, timings

    def reset(self) -> None:
        """Start of an episode: reconnect if the server was lost (waiting up to
        ``connect_timeout_s``: a restarted server may still be loading), reset its policy."""
        self._call({"type": "reset"}, self.connect_timeout_s)

    def sample(self, observation: Observation, k: int, generator: Generator) -> Candidates:
        obs = {"images": {c: np.ascontiguousarray(observation.images[c], dtype=np.uint8) for c in self.cameras},
               "state": np.asarray(observation.state, dtype=np.float64), "instruction": observation.instruction,
               "stamp_s": float(observation.stamp_s)}
        message = {"type": "sample", "k": int(k), "latent_steps": self.latent_steps, "observation": obs,
                   "generator_state": state_bytes(generator)}
        reply, wire_s = self._call(message, self.timeout_s)
        t1 = time.perf_counter()
        try:
            actions = np.array(reply["actions"], dtype=np.float32)
            latents = np.array(reply["latents"], dtype=np.float32)
            server_timings = {str(n): float(v) for n, v in reply["timings_s"].items()}
            state = bytes(reply["generator_state"])
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise RemotePolicyError(f"policy server {self.uri}: malformed candidates ({err})") from None
        h = self.chunk_size
        if actions.shape != (k, h, ACTION_DIM) or latents.shape != (k, self.latent_steps, self.latent_dim):
            raise RemotePolicyError(f"policy server {self.uri}: candidates of shape {actions.shape} / "
                                    f"{latents.shape}, expected ({k}, {h}, {ACTION_DIM}) / "
                                    f"({k}, {self.latent_steps}, {self.latent_dim})")
        try:
            set_state_bytes(generator, state)
        except ValueError as err:
            raise RemotePolicyError(f"policy server {self.uri}: malformed generator state ({err})") from None
        timings = {**server_timings, **wire_s,
                   "network": wire_s["round_trip"] - server_timings.get("server_total", 0.0)}
        timings["decode"] += time.perf_counter() - t1
        return Candidates(actions=actions, latents=latents, timings_s=timings)


def check_compatible(meta: Metadata, *, cameras: tuple[str, ...], expect_sha256: str | None = None,
                     source: str = "remote policy") -> None:
    """Refuse a served policy that does not fit this cell: its state / action dims, the cameras
    it reads, the checkpoint the configuration expects. (The CQR and SMD widths are checked
    against ``latent_dim`` like any policy's: ``control.build.check_parts``.)"""
    problems = []
    if meta.state_dim != STATE_DIM or meta.action_dim != ACTION_DIM:
        problems.append(f"state/action dims {meta.state_dim}/{meta.action_dim}, this cell uses {STATE_DIM}/{ACTION_DIM}")
    missing = sorted(set(meta.cameras) - set(cameras))
    if missing:
        problems.append(f"it reads camera(s) {missing} that [loop] cameras {list(cameras)} lacks")
    if expect_sha256 and meta.checkpoint_sha256 != expect_sha256:
        problems.append(f"checkpoint sha256 {meta.checkpoint_sha256[:12]}…, [policy] sha256 expects {expect_sha256[:12]}…")
    if problems:
        raise ValueError(f"{source}: the served policy ({meta.kind}) does not fit: " + "; ".join(problems))
