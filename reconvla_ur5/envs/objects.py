"""The object catalogue (``sim/objects.toml``): shapes, sizes, masses and colours by name.

Task files (``tasks/*.toml``) and the cluttered condition name entries of this catalogue;
:func:`object_spec` turns an entry and a pose into the scene builder's ``ObjectSpec``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

from reconvla_ur5.files import REPO_ROOT, read_toml

CATALOGUE_PATH = REPO_ROOT / "sim" / "objects.toml"
SHAPES = ("box", "cylinder")


@dataclass(frozen=True)
class CatalogueEntry:
    """One object: ``size`` is box half-extents ``(hx, hy, hz)`` or cylinder ``(radius, half_height)``, metres."""

    name: str
    shape: str
    size: tuple[float, ...]
    mass_kg: float
    rgba: tuple[float, float, float, float]
    friction: float
    distractor: bool

    @property
    def half_height_m(self) -> float:
        """Half the object's height when it stands upright (its rest height above the table)."""
        return self.size[2] if self.shape == "box" else self.size[1]

    @property
    def footprint_radius_m(self) -> float:
        """Radius of a circle on the table that covers the footprint at any yaw."""
        return math.hypot(self.size[0], self.size[1]) if self.shape == "box" else self.size[0]


def _entry(path: Path, section: str, name: str, raw: dict) -> CatalogueEntry:
    where = f"{path}: [{section}.{name}]"
    shape = raw.get("shape")
    if shape not in SHAPES:
        raise ValueError(f"{where}.shape: expected one of {SHAPES}, got {shape!r}")
    size = tuple(float(v) for v in raw.get("size", ()))
    want = 3 if shape == "box" else 2
    if len(size) != want or not all(v > 0 for v in size):
        raise ValueError(f"{where}.size: expected {want} positive numbers for a {shape}, got {raw.get('size')!r}")
    mass = float(raw.get("mass_kg", 0.0))
    if not mass > 0:
        raise ValueError(f"{where}.mass_kg: expected a positive mass in kg, got {raw.get('mass_kg')!r}")
    rgba = tuple(float(v) for v in raw.get("rgba", ()))
    if len(rgba) != 4 or not all(0.0 <= v <= 1.0 for v in rgba):
        raise ValueError(f"{where}.rgba: expected 4 numbers in [0, 1], got {raw.get('rgba')!r}")
    friction = raw.get("friction", 1.0)
    if not isinstance(friction, (int, float)) or not friction > 0:
        raise ValueError(f"{where}.friction: expected a positive sliding coefficient, got {friction!r}")
    return CatalogueEntry(name, shape, size, mass, rgba, float(friction), section == "distractors")


@functools.cache
def load_catalogue(path: Path = CATALOGUE_PATH) -> dict[str, CatalogueEntry]:
    """Every entry of the catalogue, task objects and distractors, by name."""
    data = read_toml(path, "object catalogue")
    entries: dict[str, CatalogueEntry] = {}
    for section in ("objects", "distractors"):
        for name, raw in data.get(section, {}).items():
            if name in entries:
                raise ValueError(f"{path}: object {name!r} is defined twice")
            entries[name] = _entry(path, section, name, raw)
    return entries


def catalogue_entry(name: str) -> CatalogueEntry:
    """The entry called ``name``; a ValueError lists the valid names otherwise."""
    entries = load_catalogue()
    if name not in entries:
        raise ValueError(f"{CATALOGUE_PATH}: no object {name!r}; valid: {', '.join(sorted(entries))}")
    return entries[name]


def distractor_names() -> list[str]:
    """The catalogue's distractors, in file order."""
    return [n for n, e in load_catalogue().items() if e.distractor]


def object_spec(name: str, x_m: float, y_m: float, yaw_rad: float, table_top_z_m: float = 0.0):
    """The scene builder's ``ObjectSpec`` for catalogue object ``name`` standing upright at (x, y, yaw)."""
    from reconvla_ur5.twin.scene import ObjectSpec

    e = catalogue_entry(name)
    return ObjectSpec(name=name, shape=e.shape, size=e.size, mass_kg=e.mass_kg, rgba=e.rgba,
                      pos=(float(x_m), float(y_m), float(table_top_z_m + e.half_height_m)),
                      yaw_rad=float(yaw_rad), friction=e.friction)
