"""The safety configuration the twin-server's controller enforces.

By default a factory-default UR5's: the joint limits, the force limit, no TCP box and no
planes, so a program written for a robot out of the box runs unchanged; the table is there
as the scene's physical obstacle (touching it is a contact-force stop). A cell's safety only
when asked:

* ``--config CELL.toml`` (read by ``jobs.twin_server``) — a twin cell's configuration (``[robot] kind = "twin"``, e.g.
  ``configs/sim.toml``): the limits that cell's twin runs in-process (``ProtectiveStopLimits()``,
  the TCP box of ``twin/constants.py``);
* ``--safety-config FILE.toml`` — keys that override the factory defaults (or the cell's)::

      joint_lower_rad = [...6]   joint_upper_rad = [...6]
      tcp_box_min_m = [x, y, z]  tcp_box_max_m = [x, y, z]     # the TCP stays inside
      planes = [{normal = [x, y, z], offset_m = d}]            # the TCP keeps normal·p >= d
      force_limit_n = 150.0
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from reconvla_ur5.files import read_toml
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.controller import ProtectiveStopLimits

# File key -> (ProtectiveStopLimits field, vector length or None for a number).
_KEYS = {"joint_lower_rad": ("joint_lower_rad", 6), "joint_upper_rad": ("joint_upper_rad", 6),
         "tcp_box_min_m": ("box_min_m", 3), "tcp_box_max_m": ("box_max_m", 3),
         "force_limit_n": ("force_limit_n", None)}


def factory_safety() -> ProtectiveStopLimits:
    """A factory-default UR5's: the TCP box is all of space (a new robot has no boundary)."""
    return ProtectiveStopLimits(box_min_m=(-math.inf,) * 3, box_max_m=(math.inf,) * 3,
                                force_limit_n=C.FACTORY_FORCE_LIMIT_N)


def _numbers(path, key: str, value, n: int | None):
    values = value if n is not None else [value]
    if (not isinstance(values, list) or len(values) != (n or 1)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)):
        raise ValueError(f"{path}: {key}: expected {n or 1} finite number{'s' if n else ''}, got {value!r}")
    return tuple(float(v) for v in values) if n is not None else float(values[0])


def _planes(path, value) -> tuple:
    planes = []
    for plane in value if isinstance(value, list) else [value]:
        if not isinstance(plane, dict) or set(plane) != {"normal", "offset_m"}:
            raise ValueError(f"{path}: planes: expected {{normal = [x, y, z], offset_m = d}}, got {plane!r}")
        normal = _numbers(path, "planes normal", plane["normal"], 3)
        if not any(normal):
            raise ValueError(f"{path}: planes: a normal must not be zero, got {list(normal)}")
        planes.append((normal, _numbers(path, "planes offset_m", plane["offset_m"], None)))
    return tuple(planes)


def read_safety_config(path: str | Path, base: ProtectiveStopLimits) -> ProtectiveStopLimits:
    """``base`` with the keys of the safety configuration file ``path`` replacing its values."""
    data = read_toml(path, "safety configuration")
    unknown = sorted(set(data) - set(_KEYS) - {"planes"})
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; expected some of {sorted([*_KEYS, 'planes'])}")
    changes = {field: _numbers(path, key, data[key], n) for key, (field, n) in _KEYS.items() if key in data}
    if "planes" in data:
        changes["planes"] = _planes(path, data["planes"])
    try:
        return dataclasses.replace(base, **changes)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
