"""How our Observation feeds a π0 checkpoint and how its actions become our 7-D action.

A checkpoint names its own camera features (``observation.images.base_0_rgb``, ...), its own
state vector and its own action vector. ``Pi0IOMap`` is the configuration between them; it
lives in the checkpoint folder as ``reconvla_io.json`` or is passed to the loader:

- ``cameras``: our camera name (``scene``, ``wrist``) -> the checkpoint image feature it feeds.
  Checkpoint cameras nobody feeds are passed as LeRobot's masked empty image.
- ``state_index[i]``: where our state dim ``i`` (``[x, y, z, qx, qy, qz, qw, grip]``) goes in the
  checkpoint state vector; checkpoint dims nobody fills are 0 (openpi's padding).
- ``action_index[j]``, ``action_scale[j]``, ``action_offset[j]``: our action dim ``j``
  (``[dx, dy, dz, drx, dry, drz, grip]``) is ``scale * a_ckpt[index] + offset``, taken after
  the checkpoint's own post-processor (unnormalised). ``grip`` is then clipped to [0, 1].

The checkpoint must emit base-frame position deltas (m) and rotation-vector deltas (rad) in
the dims it maps; an Euler-angle or joint-space checkpoint needs fine-tuning, not a map.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from reconvla_ur5.conventions import ACTION_DIM, CAMERAS, STATE_DIM

IO_FILENAME = "reconvla_io.json"
TOKENIZER_DIRNAME = "tokenizer"  # the checkpoint folder's local tokenizer
# Our LeRobotDataset image features: a checkpoint trained on them needs no reconvla_io.json.
OUR_IMAGE_KEYS = {camera: f"observation.images.{camera}" for camera in CAMERAS}


@dataclass(frozen=True)
class Pi0IOMap:
    """Our cameras/state/action <-> a π0 checkpoint's features (see the module docstring)."""

    cameras: dict[str, str]
    state_index: tuple[int, ...] = tuple(range(STATE_DIM))
    action_index: tuple[int, ...] = tuple(range(ACTION_DIM))
    action_scale: tuple[float, ...] = (1.0,) * ACTION_DIM
    action_offset: tuple[float, ...] = (0.0,) * ACTION_DIM

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("Pi0IOMap.cameras is empty; map at least one of our cameras "
                             "to a checkpoint image feature")
        for name, length in (("state_index", STATE_DIM), ("action_index", ACTION_DIM),
                             ("action_scale", ACTION_DIM), ("action_offset", ACTION_DIM)):
            if len(getattr(self, name)) != length:
                raise ValueError(f"Pi0IOMap.{name} needs {length} entries, "
                                 f"got {len(getattr(self, name))}")
        if len(set(self.state_index)) != STATE_DIM:
            raise ValueError(f"Pi0IOMap.state_index has repeated entries: {self.state_index}")
        if len(set(self.cameras.values())) != len(self.cameras):
            raise ValueError(f"Pi0IOMap.cameras feeds one checkpoint camera twice: {self.cameras}")

    def check_against(self, image_keys: list[str], state_dim: int, action_dim: int,
                      where: str) -> None:
        """Raise ValueError naming ``where`` when the checkpoint's features cannot take this map."""
        unknown = sorted(set(self.cameras.values()) - set(image_keys))
        if unknown:
            raise ValueError(f"{where}: camera feature(s) {unknown} are not in the checkpoint; "
                             f"its image features are {image_keys}")
        if max(self.state_index) >= state_dim or min(self.state_index) < 0:
            raise ValueError(f"{where}: state_index {self.state_index} does not fit the "
                             f"checkpoint's observation.state of shape ({state_dim},)")
        if max(self.action_index) >= action_dim or min(self.action_index) < 0:
            raise ValueError(f"{where}: action_index {self.action_index} does not fit the "
                             f"checkpoint's action of shape ({action_dim},)")

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json_file(cls, path: Path) -> Pi0IOMap:
        """Read ``reconvla_io.json``; a malformed file is a ValueError naming it."""
        try:
            raw = json.loads(Path(path).read_text())
            return cls(cameras={str(k): str(v) for k, v in raw["cameras"].items()},
                       **{key: tuple(raw[key]) for key in ("state_index", "action_index",
                                                           "action_scale", "action_offset")
                          if key in raw})
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"{path}: not a π0 I/O map (needs 'cameras': {{our name: "
                             f"checkpoint image key}}, optional index/scale/offset lists): "
                             f"{err!r}") from err
