"""The compact policy's sizes, checkpoint names and input pre-processing: what both of its
runtimes share — the torch modules (``policy.compact``) and the ONNX graphs
(``policy.compact_onnx``, which samples without importing torch)."""

from __future__ import annotations

import json
import os
import re
import zlib
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np

from reconvla_ur5.conventions import ACTION_DIM, CAMERAS, STATE_DIM

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CHECKPOINT_FORMAT = "reconvla-compact-flow/1"


@dataclass(frozen=True)
class CompactFlowConfig:
    """Sizes of the compact policy; stored as ``config.json`` next to the weights."""

    cameras: tuple[str, ...] = CAMERAS
    image_size: int = 64  # encoder input (pixels, square); frames are area-resized to it
    conv_channels: tuple[int, ...] = (16, 32, 64, 64)  # each conv halves the resolution
    chunk_size: int = 8
    width: int = 128  # token width of prefix and expert; also the latent size L
    expert_layers: int = 3
    heads: int = 4
    mlp_ratio: int = 4
    vocab_buckets: int = 1024  # hashed word vocabulary (bucket 0 is padding)
    max_words: int = 12
    num_steps: int = 10  # Euler denoising steps
    # The demonstrations command the gripper open (0) or closed (1). A raw flow output such
    # as 0.03 moves the fingers a little, the grip state then looks like "closing" and the
    # policy closes on nothing (seen on the twin); so grip snaps to 0/1 here. None: clip only.
    grip_threshold: float | None = 0.5
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM

    def __post_init__(self):
        # Sizes from a checkpoint's config.json: a zero or a string here would only fail later
        # as a ZeroDivisionError or a shape error deep in the network.
        sizes = {name: getattr(self, name) for name in ("image_size", "chunk_size", "width", "expert_layers",
                                                         "heads", "mlp_ratio", "vocab_buckets", "max_words",
                                                         "num_steps")}
        sizes.update({f"conv_channels[{i}]": c for i, c in enumerate(self.conv_channels)})
        for name, value in sizes.items():
            least = 2 if name == "vocab_buckets" else 1  # bucket 0 pads: words need one more
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= least):
                raise ValueError(f"{name}: expected an integer >= {least}, got {value!r}")
        if (self.action_dim, self.state_dim) != (ACTION_DIM, STATE_DIM):
            raise ValueError(f"action_dim/state_dim: this application's are {ACTION_DIM}/{STATE_DIM}, "
                             f"got {self.action_dim}/{self.state_dim}")
        if self.grip_threshold is not None and not (isinstance(self.grip_threshold, (int, float))
                                                    and 0.0 < self.grip_threshold < 1.0):
            raise ValueError(f"grip_threshold: expected null or a number in (0, 1), got {self.grip_threshold!r}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be a multiple of heads {self.heads}")
        if self.image_size % (2 ** len(self.conv_channels)):
            raise ValueError(f"image_size {self.image_size} must be divisible by "
                             f"2**len(conv_channels) = {2 ** len(self.conv_channels)}")
        if not (self.cameras and all(isinstance(c, str) and c for c in self.cameras)):
            raise ValueError(f"cameras: expected at least one camera name, got {list(self.cameras)!r}")

    @property
    def tokens_per_camera(self) -> int:
        side = self.image_size // (2 ** len(self.conv_channels))
        return side * side

    def to_json(self) -> dict:
        return {**asdict(self), "cameras": list(self.cameras),
                "conv_channels": list(self.conv_channels)}

    @classmethod
    def from_json(cls, data: dict, source: str = "config") -> CompactFlowConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{source}: unknown field(s) {unknown}; expected some of {sorted(known)}")
        kwargs = dict(data)
        for name in ("cameras", "conv_channels"):
            if name in kwargs:
                if not isinstance(kwargs[name], list):
                    raise ValueError(f"{source}: {name}: expected a list, got {kwargs[name]!r}")
                kwargs[name] = tuple(kwargs[name])
        try:
            return cls(**kwargs)
        except ValueError as err:
            raise ValueError(f"{source}: {err}") from None


# ── Pre-processing shared by training and inference ──────────────────────


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """Area-resize one ``(H, W, 3)`` uint8 RGB frame to ``(size, size, 3)`` uint8.

    Training data goes through the same function, so training and inference see the
    same pixels.
    """
    if frame.shape[0] == size and frame.shape[1] == size:
        return np.ascontiguousarray(frame)
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


def observation_arrays(config: CompactFlowConfig, observation) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """One observation checked and resized for the encoder: each camera's ``(S, S, 3)`` uint8
    frame and the 8-D state (float64); a ``ValueError`` naming the bad field otherwise."""
    frames = {}
    for cam in config.cameras:
        if cam not in observation.images:
            raise ValueError(f"observation.images: missing camera {cam!r}; expected cameras "
                             f"{list(config.cameras)}, got {sorted(observation.images)}")
        frame = np.asarray(observation.images[cam])
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"observation.images[{cam!r}]: expected an (H, W, 3) uint8 RGB "
                             f"frame, got shape {frame.shape} dtype {frame.dtype}")
        frames[cam] = resize_frame(frame, config.image_size)
    state = np.asarray(observation.state, dtype=np.float64)
    if state.shape != (config.state_dim,):
        raise ValueError(f"observation.state: expected shape ({config.state_dim},) "
                         f"[x, y, z, qx, qy, qz, qw, grip], got {state.shape}")
    if not np.all(np.isfinite(state)):
        raise ValueError(f"observation.state: must be finite, got {state.tolist()}")
    return frames, state


def check_noise_shape(config: CompactFlowConfig, shape: tuple[int, ...]) -> None:
    expected = (config.chunk_size, config.action_dim)
    if len(shape) != 3 or tuple(shape[1:]) != expected:
        raise ValueError(f"noise: expected shape (K, {expected[0]}, {expected[1]}), got {tuple(shape)}")


def tokenize_instruction(text: str, buckets: int, max_words: int) -> np.ndarray:
    """Hash the lower-cased words of ``text`` into ``[1, buckets)``; 0 pads to ``max_words``.

    crc32 is stable across processes (unlike ``hash``), so a checkpoint keeps its meaning.
    """
    words = re.findall(r"[a-z0-9]+", text.lower())[:max_words]
    ids = np.zeros(max_words, dtype=np.int64)
    for i, word in enumerate(words):
        ids[i] = 1 + zlib.crc32(word.encode()) % (buckets - 1)
    return ids



FAST_ENV = "RECONVLA_COMPACT_FAST"


def fast_default() -> tuple[bool, bool]:
    """``(fast, traced)`` from ``RECONVLA_COMPACT_FAST``: both on unless it is 0 / false / no /
    off (both off) or ``onnx`` (traced off)."""
    value = os.environ.get(FAST_ENV, "1").strip().lower()
    if value in ("0", "false", "no", "off"):
        return False, False
    return True, value != "onnx"



def read_config(folder: str | Path) -> CompactFlowConfig:
    """The model sizes of a checkpoint folder written by ``CompactFlowPolicy.save``; a
    ``FileNotFoundError`` / ``ValueError`` naming the file otherwise."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"checkpoint folder {folder} does not exist")
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"checkpoint {folder}: missing {name} "
                                    f"(expected {CONFIG_FILE} + {WEIGHTS_FILE})")
    cfg_path = folder / CONFIG_FILE
    try:
        data = json.loads(cfg_path.read_text())
    except (ValueError, UnicodeDecodeError, RecursionError) as err:  # ValueError: also a 5000-digit number
        raise ValueError(f"{cfg_path}: not valid JSON ({err})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{cfg_path}: field 'format' must be {CHECKPOINT_FORMAT!r}")
    if not isinstance(data.get("model"), dict):
        raise ValueError(f"{cfg_path}: field 'model' must be an object of model sizes")
    try:
        return CompactFlowConfig.from_json(data["model"], source=f"{cfg_path} 'model'")
    except TypeError as err:
        raise ValueError(f"{cfg_path} 'model': {err}") from None
