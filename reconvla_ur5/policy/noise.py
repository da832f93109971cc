"""The loop's noise source: torch's CPU normal stream, drawn without importing torch.

A decision's K candidates come from K noise draws of one seeded generator per episode. The
policies were built around ``torch.Generator`` (``torch.randn(shape, generator=g)``), and the
recorded campaigns were drawn from it. Importing torch costs a ``run`` 1.5–2 s of its ~3 s
start-up (``docs/bench-throughput.md``), while the ONNX path samples without it; so the loop
draws its noise here, the same stream torch's CPU generator gives:

- the same Mersenne Twister (MT19937) with torch's seeding (``init_genrand`` of the seed's low
  32 bits), here numpy's ``MT19937`` bit generator set to that state;
- the same transforms of its 32-bit draws: for 16 values or more, torch's ``normal_fill``
  (24-bit uniforms, Box–Muller on each block of 16: the first 8 give the cosines, the last 8 the
  sines; a tail that is not a whole block re-draws the last 16); below 16, its
  ``normal_distribution<double>`` (53-bit uniforms from two draws, a cached second sample).

The values agree with torch's within float32 rounding of ``log`` / ``cos`` / ``sin`` (torch's
AVX2 polynomials against numpy's; ≤ 4e-7 seen, ``tests/policy/test_noise.py`` checks 1e-6), and
the generator advances exactly as torch's does, so the draws of an episode stay in step.
``torch_state`` / ``set_torch_state`` read and write torch's own state bytes (what
``torch.Generator.get_state`` gives): the remote policy's wire carries them, and a torch-based
policy can continue the stream with a ``torch.Generator``.
"""

from __future__ import annotations

import math
import struct

import numpy as np

_N = 624  # MT19937 words
STATE_BYTES = 5056  # torch's CPUGeneratorImplState (torch.Generator().get_state())
_HEAD = struct.Struct("<QiiQ")  # the_initial_seed, left, seeded, next
_TAIL = struct.Struct("<dddi4xf?3x")  # normal_x, normal_y, normal_rho, normal_is_valid; float cache


def _init_genrand(seed: int) -> np.ndarray:
    key = np.empty(_N, np.uint32)
    x = seed & 0xFFFFFFFF
    key[0] = x
    for j in range(1, _N):
        x = (1812433253 * (x ^ (x >> 30)) + j) & 0xFFFFFFFF
        key[j] = x
    return key


class SeededNoise:
    """``normal(shape)``: float32 standard normals, the values ``torch.randn(shape,
    generator=torch.Generator().manual_seed(seed))`` draws, in the same order."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._bits = np.random.MT19937(0)
        self._set(_init_genrand(self.seed), _N)
        self._cached: float | None = None  # normal_distribution<double>'s second sample

    def _set(self, key: np.ndarray, pos: int) -> None:
        self._bits.state = {"bit_generator": "MT19937", "state": {"key": key, "pos": pos}}

    def _raw(self, n: int) -> np.ndarray:
        return self._bits.random_raw(n).astype(np.uint32)

    def normal(self, shape) -> np.ndarray:
        shape = tuple(int(s) for s in shape)
        n = math.prod(shape)
        if n >= 16:
            out = self._fill(n)
        else:
            out = np.array([self._normal_double() for _ in range(n)], np.float32)
        return out.reshape(shape)

    def _fill(self, n: int) -> np.ndarray:
        u = _uniform24(self._raw(n))
        whole = n - n % 16
        out = np.empty(n, np.float32)
        out[:whole] = _box_muller16(u[:whole].reshape(-1, 16)).reshape(-1)
        if n % 16:  # torch re-draws the last 16 values
            out[whole:] = u[whole:]
            out[n - 16:] = _box_muller16(_uniform24(self._raw(16)).reshape(1, 16)).reshape(-1)
        return out

    def _normal_double(self) -> float:
        if self._cached is not None:
            value, self._cached = self._cached, None
            return value
        r = self._raw(4).astype(np.uint64)
        u1, u2 = (float(((r[i] & 0x1FFFFF) << np.uint64(32)) | r[i + 1]) * 2.0 ** -53 for i in (0, 2))
        radius = math.sqrt(-2.0 * math.log1p(-u2))
        theta = 2.0 * math.pi * u1
        self._cached = radius * math.sin(theta)
        return radius * math.cos(theta)

    # torch's state bytes ------------------------------------------------

    def torch_state(self) -> bytes:
        """This generator's state as ``torch.Generator.get_state()`` lays it out."""
        st = self._bits.state["state"]
        pos = int(st["pos"])
        left, nxt = (1, pos) if pos == _N else (_N + 1 - pos, pos)
        cached = self._cached is not None
        return (_HEAD.pack(self.seed & 0xFFFFFFFFFFFFFFFF, left, 1, nxt)
                + st["key"].astype("<u8").tobytes()
                + _TAIL.pack(0.0, self._cached if cached else 0.0, 0.0, int(cached), 0.0, False))

    def set_torch_state(self, state: bytes) -> None:
        """Take the state a ``torch.Generator`` (or ``torch_state``) gave; a ``ValueError`` for
        bytes that are not one."""
        if len(state) != STATE_BYTES:
            raise ValueError(f"a torch CPU generator state is {STATE_BYTES} bytes, got {len(state)}")
        seed, left, seeded, nxt = _HEAD.unpack_from(state, 0)
        key = np.frombuffer(state, "<u8", _N, _HEAD.size)
        _, normal_y, _, valid, _, _ = _TAIL.unpack_from(state, _HEAD.size + 8 * _N)
        if not (1 <= left <= _N + 1 and 0 <= nxt <= _N and (key >> 32 == 0).all()):
            raise ValueError("not a torch CPU generator state (its Mersenne Twister fields are out of range)")
        self.seed = seed
        self._set(key.astype(np.uint32), _N if left == 1 else nxt)
        self._cached = normal_y if valid else None


def _uniform24(raw: np.ndarray) -> np.ndarray:
    return (raw & np.uint32(0xFFFFFF)).astype(np.float32) * np.float32(2.0 ** -24)


def _box_muller16(u: np.ndarray) -> np.ndarray:
    """torch's ``normal_fill_16`` on rows of 16 uniforms (mean 0, std 1), in float32."""
    radius = np.sqrt(np.float32(-2.0) * np.log(np.float32(1.0) - u[:, :8]))
    theta = np.float32(2.0 * math.pi) * u[:, 8:]
    return np.concatenate([radius * np.cos(theta), radius * np.sin(theta)], axis=1).astype(np.float32)


def normal(generator, shape) -> np.ndarray:
    """Standard normals (float32, ``shape``) from a ``SeededNoise`` or a ``torch.Generator``:
    what a policy draws its candidates' noise with."""
    if isinstance(generator, SeededNoise):
        return generator.normal(shape)
    return torch_normal(generator, shape).cpu().numpy()


def torch_normal(generator, shape):
    """The same as a CPU float32 tensor, for the torch-based policies (``torch.randn`` itself
    for a ``torch.Generator``, on its device)."""
    import torch

    if isinstance(generator, SeededNoise):
        return torch.from_numpy(generator.normal(shape))
    return torch.randn(tuple(shape), generator=generator, dtype=torch.float32, device=generator.device)


def state_bytes(generator) -> bytes:
    """A ``SeededNoise``'s or a ``torch.Generator``'s state in torch's layout (the remote
    policy's wire)."""
    if isinstance(generator, SeededNoise):
        return generator.torch_state()
    return generator.get_state().numpy().tobytes()


def set_state_bytes(generator, state: bytes) -> None:
    """Set either kind of generator from torch-layout state bytes; ``ValueError`` if they are not."""
    if isinstance(generator, SeededNoise):
        generator.set_torch_state(state)
        return
    import torch

    try:
        generator.set_state(torch.frombuffer(bytearray(state), dtype=torch.uint8))
    except RuntimeError as err:
        raise ValueError(f"not a torch CPU generator state ({err})") from None
