"""The RTDE port (30004): version negotiation, recipe set-up, start/pause, input packages.

ur_rtde reads exactly one reply per set-up request, so the server answers each request
with one frame and never sends unsolicited text messages. Data packages flow from the
control box's tick once the client has sent ``S``.
"""

from __future__ import annotations

import logging
import struct

from reconvla_ur5.twin.server import protocol as P
from reconvla_ur5.twin.server.control_box import ControlBox, Session
from reconvla_ur5.twin.server.net import Connection

log = logging.getLogger(__name__)


def _read_frame(conn: Connection) -> tuple[int, bytes]:
    size, msg_type = P.HEADER.unpack(conn.recv_exact(P.HEADER.size))
    if size < P.HEADER.size:
        raise P.ProtocolError(f"RTDE header announces {size} bytes, fewer than the header itself")
    return msg_type, conn.recv_exact(size - P.HEADER.size)


def _setup_reply(recipe_id: int, types: list[str]) -> bytes:
    return bytes([recipe_id]) + ",".join(types).encode("ascii")


def handle(box: ControlBox, conn: Connection) -> None:
    """Serve one RTDE client until it disconnects."""
    session = Session(conn)
    protocol_version = 1
    try:
        while True:
            msg_type, payload = _read_frame(conn)
            if msg_type == P.REQUEST_PROTOCOL_VERSION:
                (requested,) = struct.unpack(">H", payload[:2])
                accepted = requested in (1, P.PROTOCOL_VERSION)
                if accepted:
                    protocol_version = requested
                conn.send(P.frame(msg_type, bytes([int(accepted)])))
            elif msg_type == P.GET_URCONTROL_VERSION:
                conn.send(P.frame(msg_type, struct.pack(">IIII", *box.controller_version)))
            elif msg_type == P.CONTROL_PACKAGE_SETUP_OUTPUTS:
                if protocol_version >= 2:
                    (frequency,) = struct.unpack(">d", payload[:8])
                    names = P.parse_names(payload[8:])
                else:
                    frequency, names = box.rate_hz, P.parse_names(payload)
                recipe_id, types = box.setup_outputs(session, names, frequency)
                conn.send(P.frame(msg_type, _setup_reply(recipe_id, types)))
            elif msg_type == P.CONTROL_PACKAGE_SETUP_INPUTS:
                recipe_id, types = box.setup_inputs(session, P.parse_names(payload))
                if recipe_id == 0:
                    log.info("%s: input recipe refused: %s", conn.peer, ",".join(types))
                conn.send(P.frame(msg_type, _setup_reply(recipe_id, types)))
            elif msg_type == P.CONTROL_PACKAGE_START:
                # Reply before the first data package, so the client reads its answer first.
                ok = bool(session.outputs)
                conn.send(P.frame(msg_type, bytes([int(ok)])))
                if ok:
                    box.start_session(session)
            elif msg_type == P.CONTROL_PACKAGE_PAUSE:
                box.pause_session(session)
                conn.send(P.frame(msg_type, b"\x01"))
            elif msg_type == P.DATA_PACKAGE:
                if payload:
                    box.write_inputs(session, payload[0], payload[1:])
            else:
                log.info("%s: ignoring RTDE message type %d", conn.peer, msg_type)
    except (P.ProtocolError, struct.error) as exc:
        log.warning("%s: closing, not RTDE: %s", conn.peer, exc)
    finally:
        box.end_session(session)
