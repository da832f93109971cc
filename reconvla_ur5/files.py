"""Reading and writing the project's data files (TOML configuration, JSON records, artifact folders).

One place for the two rules of docs/conventions.md's "What bad input gets": a file that is missing or
malformed is a one-line ``ValueError`` naming it, and a file or folder is written through a
temporary name and renamed, so a reader never sees half of it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import tempfile
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]  # the checkout: configs/, tasks/, sim/, checkpoints/


def read_toml(path: str | Path, what: str = "file") -> dict:
    """The parsed TOML at ``path``; ``ValueError`` naming the file when it is missing or malformed."""
    path = Path(path)
    try:
        found = path.is_file()
    except OSError as err:  # a name too long for the file system
        raise ValueError(f"{path}: {what}: {err.strerror}") from None
    if not found:
        raise ValueError(f"{path}: {what} not found")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as err:  # also [[[[…]]]], a 5000-digit number
        raise ValueError(f"{path}: not valid TOML ({err})") from None


def json_safe(value):
    """JSON-safe copy: arrays → lists, numpy scalars → Python ones, non-finite floats → None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_text_atomic(path: str | Path, text: str, *, durable: bool = False) -> Path:
    """Write ``text`` to ``path`` through a temporary name (parents made).

    ``durable`` also fsyncs the file and its folder, so a crash (SIGKILL, power loss) leaves
    the old file or the new one, never a torn one — what a crash-safe store needs.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        if durable:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    if durable:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


def write_json_atomic(path: str | Path, data, *, indent: int = 2, durable: bool = False) -> Path:
    """:func:`write_text_atomic` of ``data`` made :func:`json_safe`, as JSON."""
    return write_text_atomic(path, json.dumps(json_safe(data), indent=indent) + "\n", durable=durable)


@contextlib.contextmanager
def atomic_folder(out: Path) -> Iterator[Path]:
    """An artifact folder that appears complete or not at all: yield a temporary sibling of
    ``out`` to write into; on success it replaces ``out``.

    On any exception the temporary folder is removed and ``out`` is left as it was. An
    existing ``out`` is moved aside first and deleted only after the new folder is in place,
    so a crash between the two renames leaves the old artifact under a dot-name, never a
    half-written one under ``out``.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rmdir(old)
        os.replace(out, old)
    os.replace(tmp, out)
    # mkdtemp/mkstemp make 0700 folders and 0600 files; artifacts are meant to be read by all.
    os.chmod(out, 0o755)
    for path in out.rglob("*"):
        os.chmod(path, 0o755 if path.is_dir() else 0o644)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def sha256_file(path: str | Path) -> str | None:
    """The file's sha256 (hex), read in blocks; ``None`` when there is no such file."""
    path = Path(path)
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def repo_relative(path: str | Path | None, root: str | Path = REPO_ROOT) -> str | None:
    """``path`` as written in committed reports: relative to the checkout ``root`` when inside
    it, else ``<outside>/NAME`` — a report never carries the folder layout of the machine it
    ran on."""
    if path is None:
        return None
    p = Path(path)
    if not p.is_absolute():
        return str(p)
    try:
        return str(p.resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return f"<outside>/{p.name}"


def shown_path(path: str | Path) -> str:
    """``path`` as a command prints it: relative to the checkout when inside it, else as given."""
    rel = repo_relative(Path(path).resolve())
    return rel if not rel.startswith("<outside>/") else str(path)
