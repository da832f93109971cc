"""Fuzzing calibration artifacts (``reliability/_io.py``, ``cqr.py`` and ``smd.py`` ``load``): the
sim cell's calibration/sim/{cqr,cqr-piw,smd} with their JSON fields mutated, their JSON bytes
corrupted, their tensors replaced (NaN, shape, dtype, missing, extra) and their safetensors
bytes corrupted.

Property: a one-line ``ValueError`` naming the artifact's file, or an artifact whose numbers
are usable (SMD: finite statistics, a positive finite threshold or none; CQR: a finite
offset or none, finite scores); the files themselves are never changed by loading.
"""

from __future__ import annotations

import json
import shutil
import struct

import numpy as np
import pytest
from fuzz.common import (
    REPO_ROOT,
    assert_one_line_error,
    corrupted_bytes,
    examples,
    mutated_tree,
    snapshot,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import load_file, save_file

from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD

SHIPPED = REPO_ROOT / "calibration" / "sim"
KINDS = {"cqr": ("cqr", CQR), "cqr-piw": ("cqr", CQR), "smd": ("smd", SMD)}
JSON_KEYS = {"cqr": ("variant", "taus", "score_tau", "alpha", "offset", "feature_width", "hidden", "target_dims", "seed",
                     "max_epochs", "batch_size", "lr", "val_fraction", "patience", "num_threads", "kind",
                     "format_version", "n_cal", "history"),
             "smd": ("width", "ridge", "n_fit", "threshold", "threshold_info", "kind", "format_version")}
DTYPES = (np.float16, np.float32, np.float64, np.int8, np.int32, np.int64, np.uint8, np.bool_)


def _copy(tmp_path_factory, folder: str):
    dst = tmp_path_factory.mktemp("artifact") / folder
    shutil.copytree(SHIPPED / folder, dst)
    return dst


def _check(folder, stem: str, cls) -> None:
    before = snapshot(folder)
    try:
        loaded = cls.load(folder)
    except ValueError as err:
        assert_one_line_error(err, folder)
    else:
        if cls is SMD:
            assert loaded.threshold is None or (np.isfinite(loaded.threshold) and loaded.threshold > 0)
            assert np.isfinite(loaded.mean).all() and np.isfinite(loaded.chol).all()
            assert (np.diag(loaded.chol) > 0).all()
            d = loaded.score(np.zeros((3, loaded.width)))
            assert np.isfinite(d).all() and (d >= 0).all()
        else:
            assert loaded.offset is None or np.isfinite(loaded.offset)
            assert isinstance(loaded.feature_width, int) and loaded.feature_width >= 1
            # Scores may be NaN (weights of 1e29 overflow float32 arithmetic): the loop never
            # chooses a NaN-scored candidate, it holds. They must come out, not raise.
            assert loaded.predict_raw(np.zeros((3, loaded.feature_width))).shape == (3,)
    assert snapshot(folder) == before, "loading changed the artifact's files"


@pytest.mark.parametrize("folder", sorted(KINDS))
def test_shipped_artifacts_load(tmp_path_factory, folder):
    stem, cls = KINDS[folder]
    _check(_copy(tmp_path_factory, folder), stem, cls)


@pytest.mark.parametrize("folder", sorted(KINDS))
@settings(max_examples=examples(40))
@given(data=st.data())
def test_mutated_json(tmp_path_factory, folder, data):
    stem, cls = KINDS[folder]
    dst = _copy(tmp_path_factory, folder)
    path = dst / f"{stem}.json"
    tree = data.draw(mutated_tree(json.loads(path.read_text()), {"": JSON_KEYS[stem]}), label="json")
    path.write_text(json.dumps(tree))  # NaN / Infinity as Python's json writes them
    _check(dst, stem, cls)


@pytest.mark.parametrize("folder", sorted(KINDS))
@settings(max_examples=examples(25))
@given(data=st.data())
def test_corrupted_json_bytes(tmp_path_factory, folder, data):
    stem, cls = KINDS[folder]
    dst = _copy(tmp_path_factory, folder)
    path = dst / f"{stem}.json"
    path.write_bytes(data.draw(corrupted_bytes(path.read_bytes()), label="bytes"))
    _check(dst, stem, cls)


@st.composite
def mutated_tensors(draw, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = dict(tensors)
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(sorted(out) or ["x"]))
        a = out.get(name, np.zeros(3, np.float32))
        kind = draw(st.sampled_from(("nan", "inf", "shape", "dtype", "delete", "extra", "scale", "empty")))
        if kind in ("nan", "inf") and a.size:
            a = a.astype(np.float32 if a.dtype.kind != "f" else a.dtype, copy=True)
            a.reshape(-1)[draw(st.integers(0, a.size - 1))] = np.nan if kind == "nan" else -np.inf
        elif kind == "shape":
            shape = list(a.shape) or [1]
            i = draw(st.integers(0, len(shape) - 1))
            shape[i] = draw(st.sampled_from((0, 1, shape[i] + 1, max(shape[i] - 1, 0))))
            if draw(st.booleans()):
                shape.append(1)
            a = np.zeros(shape, a.dtype)
        elif kind == "dtype":
            with np.errstate(all="ignore"):  # a NaN cast to an integer type, 1e300 to float16: any value will do
                a = a.astype(draw(st.sampled_from(DTYPES)))
        elif kind == "delete":
            out.pop(name, None)
            continue
        elif kind == "extra":
            name = draw(st.sampled_from(("extra", "net.99.weight", "mean2", "")))
            a = np.zeros(2, np.float32)
        elif kind == "scale":
            with np.errstate(all="ignore"):  # float16 × 1e30 is inf, inf × 0 NaN: that is the point
                a = a * draw(st.sampled_from((0.0, -1.0, 1e30, 1e-30)))
        else:
            a = np.zeros((0,), a.dtype)
        out[name] = np.ascontiguousarray(a)
    return out


@pytest.mark.parametrize("folder", sorted(KINDS))
@settings(max_examples=examples(30))
@given(data=st.data())
def test_mutated_tensors(tmp_path_factory, folder, data):
    stem, cls = KINDS[folder]
    dst = _copy(tmp_path_factory, folder)
    path = dst / f"{stem}.safetensors"
    tensors = data.draw(mutated_tensors(load_file(path)), label="tensors")
    if not all(tensors):  # safetensors refuses to write an empty name
        tensors = {k or "_": v for k, v in tensors.items()}
    save_file(tensors, path)
    _check(dst, stem, cls)


@st.composite
def corrupted_safetensors(draw, raw: bytes) -> bytes:
    """Header-aware corruption: the JSON header's shapes, dtypes or offsets edited, or its
    announced length wrong; else byte-level corruption."""
    if draw(st.booleans()):
        return draw(corrupted_bytes(raw))
    (n,) = struct.unpack("<Q", raw[:8])
    header, body = json.loads(raw[8:8 + n]), raw[8 + n:]
    names = sorted(k for k in header if k != "__metadata__")
    name = draw(st.sampled_from(names))
    kind = draw(st.sampled_from(("shape", "dtype", "offsets", "length")))
    if kind == "shape":
        header[name]["shape"] = draw(st.lists(st.sampled_from((0, 1, 2, 7, 2**31, 2**62, -1)), max_size=4))
    elif kind == "dtype":
        header[name]["dtype"] = draw(st.sampled_from(("F16", "BF16", "F64", "I64", "BOOL", "U8", "F8_E4M3", "XX", "")))
    elif kind == "offsets":
        header[name]["data_offsets"] = draw(st.lists(st.integers(-5, len(body) + 100), min_size=0, max_size=3))
    text = json.dumps(header).encode()
    length = len(text) if kind != "length" else draw(st.sampled_from((0, 1, len(text) - 1, len(text) + 1, 2**63)))
    return struct.pack("<Q", length) + text + body


@pytest.mark.parametrize("folder", sorted(KINDS))
@settings(max_examples=examples(30))
@given(data=st.data())
def test_corrupted_safetensors_bytes(tmp_path_factory, folder, data):
    stem, cls = KINDS[folder]
    dst = _copy(tmp_path_factory, folder)
    path = dst / f"{stem}.safetensors"
    path.write_bytes(data.draw(corrupted_safetensors(path.read_bytes()), label="bytes"))
    _check(dst, stem, cls)


# --- regressions: the examples the fuzzing found (docs/reliability.md, "Fuzzing") -----------------

@pytest.mark.parametrize("field, value", [("seed", float("inf")), ("feature_width", float("inf")),
                                          ("max_epochs", float("inf")), ("target_dims", [float("inf")])])
def test_cqr_infinite_integer_field(tmp_path_factory, field, value):
    """Before: ``int(Infinity)`` raised OverflowError out of CQR.load (a traceback). After: a
    one-line ValueError naming cqr.json."""
    dst = _copy(tmp_path_factory, "cqr")
    cfg = json.loads((dst / "cqr.json").read_text())
    (dst / "cqr.json").write_text(json.dumps({**cfg, field: value}))
    with pytest.raises(ValueError) as err:
        CQR.load(dst)
    assert_one_line_error(err.value, dst / "cqr.json")


@pytest.mark.parametrize("field, value", [("feature_width", 10**9), ("hidden", [128, 10**9]),
                                          ("hidden", [2**63]), ("feature_width", 2**64)])
def test_cqr_huge_sizes_allocate_nothing(tmp_path_factory, field, value):
    """Before: the model was built from the JSON's sizes before the tensors were compared, so
    ``hidden: [128, 1e9]`` asked torch for 512 GB (RuntimeError "can't allocate memory", or the
    machine swapping; 2**63 a TypeError out of torch). After: the shapes are compared first (on
    torch's meta device), a size torch cannot describe is a ValueError naming cqr.json."""
    dst = _copy(tmp_path_factory, "cqr")
    cfg = json.loads((dst / "cqr.json").read_text())
    (dst / "cqr.json").write_text(json.dumps({**cfg, field: value}))
    with pytest.raises(ValueError, match="has shape|out of range") as err:  # 2**63: torch has no such size
        CQR.load(dst)
    assert_one_line_error(err.value, dst)


@pytest.mark.parametrize("text", ["[" * 20000 + "]" * 20000, "1" * 5000])
@pytest.mark.parametrize("stem, folder, cls", [("cqr", "cqr", CQR), ("smd", "smd", SMD)])
def test_json_beyond_the_parser(tmp_path_factory, stem, folder, cls, text):
    """Before: ``[[[[…]]]]`` 20000 deep raised RecursionError out of json (a traceback); a
    5000-digit number a ValueError that named no file. After: "not valid JSON", one line
    naming the file."""
    dst = _copy(tmp_path_factory, folder)
    (dst / f"{stem}.json").write_text(text)
    with pytest.raises(ValueError, match="not valid JSON") as err:
        cls.load(dst)
    assert_one_line_error(err.value, dst / f"{stem}.json")


def test_cqr_target_dims_as_a_huge_count(tmp_path_factory):
    """Before (found by the long profile, which the kernel then killed at 21 GB): an integer
    ``target_dims`` became ``list(range(target_dims))`` before its bound was checked; 2**31
    filled the memory. After: refused at once (2**40 here: a regression fails fast with
    MemoryError instead of swapping)."""
    dst = _copy(tmp_path_factory, "cqr")
    cfg = json.loads((dst / "cqr.json").read_text())
    (dst / "cqr.json").write_text(json.dumps({**cfg, "target_dims": 2**40}))
    with pytest.raises(ValueError, match="dims must select") as err:
        CQR.load(dst)
    assert_one_line_error(err.value, dst / "cqr.json")


def test_smd_float16_tensors(tmp_path_factory):
    """Before (found by the long profile): an SMD artifact whose tensors are float16 raised
    TypeError ("array type float16 is unsupported in linalg") out of SMD.load. After: read as
    float64, like any other real dtype."""
    dst = _copy(tmp_path_factory, "smd")
    tensors = load_file(dst / "smd.safetensors")
    save_file({k: v.astype(np.float16) for k, v in tensors.items()}, dst / "smd.safetensors")
    _check(dst, "smd", SMD)
