"""Artifacts as safetensors (arrays) + JSON (configuration), written atomically.

Each artifact is a pair ``<stem>.safetensors`` + ``<stem>.json`` in one folder. Both files
are written under temporary names and renamed into place, the JSON last, so a reader never
sees a half-written artifact. Nothing is pickled.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

FORMAT_VERSION = 1


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_artifact(folder, stem: str, kind: str, arrays: dict[str, np.ndarray],
                  config: dict) -> Path:
    """Write ``arrays`` and ``config`` (plus ``kind`` and the format version) under ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    _atomic_write(folder / f"{stem}.safetensors", lambda p: save_file(tensors, p))
    meta = {"kind": kind, "format_version": FORMAT_VERSION, **config}
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    _atomic_write(folder / f"{stem}.json", lambda p: Path(p).write_text(text))
    return folder


def load_artifact(folder, stem: str, kind: str, required: tuple[str, ...]
                  ) -> tuple[dict[str, np.ndarray], dict]:
    """Read back what :func:`save_artifact` wrote; a clear ``ValueError`` on anything amiss."""
    folder = Path(folder)
    json_path, st_path = folder / f"{stem}.json", folder / f"{stem}.safetensors"
    for p in (json_path, st_path):
        if not p.is_file():
            raise ValueError(f"{p}: missing; expected a {kind} artifact saved by {kind}.save()")
    try:
        config = json.loads(json_path.read_text())
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # also [[[[…]]]], a 5000-digit number
        raise ValueError(f"{json_path}: not valid JSON ({exc})") from None
    if not isinstance(config, dict) or config.get("kind") != kind:
        raise ValueError(f"{json_path}: field 'kind' must be {kind!r}; "
                         f"got {config.get('kind') if isinstance(config, dict) else config!r}")
    if config.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{json_path}: field 'format_version' must be {FORMAT_VERSION}; "
                         f"got {config.get('format_version')!r}")
    missing = [k for k in required if k not in config]
    if missing:
        raise ValueError(f"{json_path}: missing field(s) {', '.join(missing)}")
    try:
        arrays = load_file(st_path)
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{st_path}: not a readable safetensors file ({exc})") from None
    return arrays, config


def expect_array(arrays: dict[str, np.ndarray], name: str, shape: tuple[int, ...],
                 source: Path | str) -> np.ndarray:
    """``arrays[name]`` checked for presence, shape and finiteness."""
    if name not in arrays:
        raise ValueError(f"{source}: tensor {name!r} missing")
    a = arrays[name]
    if tuple(a.shape) != tuple(shape):
        raise ValueError(f"{source}: tensor {name!r} has shape {tuple(a.shape)}; "
                         f"expected {tuple(shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{source}: tensor {name!r} has NaN or infinite values")
    return a
