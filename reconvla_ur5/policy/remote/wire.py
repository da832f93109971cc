"""The remote policy's messages on the wire: msgpack maps, numpy arrays as typed buffers.

An array travels as ``{"__ndarray__": True, "dtype": "<f4", "shape": [...], "data": bytes}``
(openpi's convention; little-endian numeric dtypes only, so nothing but numbers is ever
decoded — no pickle, no objects). Every message is a map with a ``type``:

========== ================ ===================================================================
direction  type             fields
========== ================ ===================================================================
client →   ``hello``        ``protocol``, ``token`` (``None`` on loopback without one)
← server   ``metadata``     :class:`Metadata` as a map
client →   ``sample``       ``id``, ``k``, ``observation`` (images, state, instruction, stamp_s),
                            ``generator_state`` (bytes: the caller's torch generator),
                            ``latent_steps`` (latents of the first N actions of each chunk)
← server   ``candidates``   ``id``, ``actions (K, H, 7)``, ``latents (K, N, L)`` float32,
                            ``generator_state`` (after the draw), ``timings_s`` (the policy's,
                            plus ``server_decode``, ``server_encode``, ``server_total``)
client →   ``reset``        ``id``                         ← server ``ok`` with ``id``
← server   ``error``        ``id`` (``None`` when the message had none), ``error`` (one line)
========== ================ ===================================================================

The caller's generator state crosses both ways, so a decision served remotely draws exactly
the noise the same call in-process would, and the caller's generator advances the same way.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import msgpack
import numpy as np

PROTOCOL = 1
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
ALLOWED_DTYPES = ("|u1", "|i1", "<u2", "<i2", "<i4", "<i8", "<f2", "<f4", "<f8", "|b1")


class WireError(ValueError):
    """A message that does not decode to what the protocol expects (one line, names the field)."""


@dataclass(frozen=True)
class Metadata:
    """What a served policy is: checked by the client against its configuration and artifacts."""

    kind: str
    checkpoint_sha256: str
    cameras: tuple[str, ...]
    image_size: int | None
    state_dim: int
    action_dim: int
    chunk_size: int
    latent_dim: int
    protocol: int = PROTOCOL

    def to_wire(self) -> dict:
        return {"type": "metadata", **asdict(self), "cameras": list(self.cameras)}

    @classmethod
    def from_wire(cls, msg: dict) -> "Metadata":
        try:
            return cls(kind=str(msg["kind"]), checkpoint_sha256=str(msg["checkpoint_sha256"]),
                       cameras=tuple(str(c) for c in msg["cameras"]),
                       image_size=None if msg["image_size"] is None else int(msg["image_size"]),
                       state_dim=int(msg["state_dim"]), action_dim=int(msg["action_dim"]),
                       chunk_size=int(msg["chunk_size"]), latent_dim=int(msg["latent_dim"]),
                       protocol=int(msg["protocol"]))
        except (KeyError, TypeError, ValueError) as err:
            raise WireError(f"metadata: missing or malformed field ({err})") from None


def _encode_default(obj):
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj).reshape(obj.shape)  # ascontiguousarray makes 0-d arrays 1-d
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if dtype.str not in ALLOWED_DTYPES:
            raise TypeError(f"array dtype {arr.dtype} cannot travel (numeric dtypes only)")
        return {"__ndarray__": True, "dtype": dtype.str, "shape": list(arr.shape),
                "data": arr.astype(dtype, copy=False).tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} cannot travel")


def _decode_hook(obj: dict):
    if obj.get("__ndarray__") is not True:
        return obj
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype not in ALLOWED_DTYPES:
        raise WireError(f"array: dtype {dtype!r} not one of {ALLOWED_DTYPES}")
    if not (isinstance(shape, list) and all(isinstance(n, int) and n >= 0 for n in shape)):
        raise WireError(f"array: shape {shape!r} is not a list of non-negative integers")
    if not isinstance(data, bytes) or len(data) != int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize:
        raise WireError(f"array: {len(data) if isinstance(data, bytes) else type(data).__name__} bytes "
                        f"do not hold a {dtype} array of shape {shape}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def pack(message: dict) -> bytes:
    return msgpack.packb(message, default=_encode_default, use_bin_type=True)


def unpack(payload) -> dict:
    """One message from a binary frame; :class:`WireError` for anything else."""
    if not isinstance(payload, (bytes, bytearray)):
        raise WireError("expected a binary msgpack frame, got text")
    try:
        msg = msgpack.unpackb(payload, object_hook=_decode_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as err:  # msgpack raises several unrelated types on garbage
        raise WireError(f"not a msgpack message ({type(err).__name__}: {err})") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise WireError("a message must be a map with a string 'type'")
    return msg


def field(msg: dict, name: str, kind, what: str):
    """``msg[name]`` checked to be a ``kind`` (a type or tuple); the error names the field."""
    value = msg.get(name)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise WireError(f"{msg.get('type')}: field '{name}' must be {what}, got {type(value).__name__}")
    return value
