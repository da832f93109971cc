"""Artifacts (safetensors + JSON): exact file contents, atomic writes that leave nothing behind,
and a clear error for every malformed artifact."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from reconvla_ur5.reliability._io import (
    _atomic_write,
    expect_array,
    load_artifact,
    save_artifact,
)

ARRAYS = {"w": np.arange(6, dtype=np.float32).reshape(2, 3)[:, ::2],  # not contiguous
          "b": np.array([1.5], np.float64)}


def test_round_trip_and_the_exact_json_text(tmp_path):
    folder = tmp_path / "a" / "b"  # parents are created
    assert save_artifact(folder, "m", "K", ARRAYS, {"z": [1], "a": None}) == folder
    assert sorted(p.name for p in folder.iterdir()) == ["m.json", "m.safetensors"]  # no temp files
    # Indented, keys sorted, trailing newline: stable diffs when artifacts are committed.
    assert (folder / "m.json").read_text() == ('{\n  "a": null,\n  "format_version": 1,\n'
                                               '  "kind": "K",\n  "z": [\n    1\n  ]\n}\n')
    arrays, cfg = load_artifact(folder, "m", "K", ("z", "a"))
    assert cfg == {"kind": "K", "format_version": 1, "z": [1], "a": None}
    assert sorted(arrays) == ["b", "w"]
    np.testing.assert_array_equal(arrays["w"], [[0, 2], [3, 5]])
    assert arrays["w"].dtype == np.float32 and arrays["b"].dtype == np.float64


def test_saving_again_into_the_same_folder_replaces_the_artifact(tmp_path):
    save_artifact(tmp_path, "m", "K", ARRAYS, {"v": 1})
    save_artifact(tmp_path, "m", "K", {"w": np.zeros(2, np.float32)}, {"v": 2})
    arrays, cfg = load_artifact(tmp_path, "m", "K", ())
    assert cfg["v"] == 2 and list(arrays) == ["w"]


def test_atomic_write_uses_a_hidden_temp_file_beside_the_target(tmp_path):
    seen = []

    def write(p):
        seen.append(Path(p))
        Path(p).write_text("x")

    _atomic_write(tmp_path / "m.json", write)
    (tmp,) = seen
    # Same folder (so the rename is atomic), hidden, named after the target.
    assert tmp.parent == tmp_path and tmp.name.startswith(".m.json.") and tmp.name.endswith(".tmp")
    assert not tmp.exists() and (tmp_path / "m.json").read_text() == "x"
    assert os.listdir(tmp_path) == ["m.json"]


@pytest.mark.parametrize("remove_temp", [False, True])
def test_a_failed_write_leaves_nothing_and_raises_its_own_error(tmp_path, remove_temp):
    def write(p):
        Path(p).write_text("half")
        if remove_temp:  # a writer that cleaned up after itself: still its error, not ours
            os.unlink(p)
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        _atomic_write(tmp_path / "m.json", write)
    assert os.listdir(tmp_path) == []


def test_a_failed_save_keeps_the_previous_artifact(tmp_path):
    save_artifact(tmp_path, "m", "K", ARRAYS, {"v": 1})
    with pytest.raises(TypeError):
        save_artifact(tmp_path, "m", "K", ARRAYS, {"v": object()})  # not JSON-serialisable
    assert load_artifact(tmp_path, "m", "K", ())[1]["v"] == 1
    assert sorted(os.listdir(tmp_path)) == ["m.json", "m.safetensors"]


def _saved(tmp_path):
    save_artifact(tmp_path, "m", "K", ARRAYS, {"a": 1, "b": 2})
    return tmp_path / "m.json", tmp_path / "m.safetensors"


@pytest.mark.parametrize("damage, match", [
    (lambda j, s: j.unlink(), r"m\.json: missing; expected a K artifact saved by K\.save\(\)$"),
    (lambda j, s: s.unlink(), r"m\.safetensors: missing; expected a K artifact saved by K\.save\(\)$"),
    (lambda j, s: j.write_text("{"), r"m\.json: not valid JSON \("),
    (lambda j, s: j.write_text("[1, 2]"), r"m\.json: field 'kind' must be 'K'; got \[1, 2\]$"),
    (lambda j, s: j.write_text('{"kind": "Q", "format_version": 1}'),
     r"m\.json: field 'kind' must be 'K'; got 'Q'$"),
    (lambda j, s: j.write_text('{"format_version": 1}'), r"m\.json: field 'kind' must be 'K'; got None$"),
    (lambda j, s: j.write_text('{"kind": "K", "format_version": 2, "a": 1, "b": 2}'),
     r"m\.json: field 'format_version' must be 1; got 2$"),
    (lambda j, s: j.write_text('{"kind": "K", "format_version": 1, "b": 2}'),
     r"m\.json: missing field\(s\) a$"),
    (lambda j, s: j.write_text('{"kind": "K", "format_version": 1}'),
     r"m\.json: missing field\(s\) a, b$"),
    (lambda j, s: s.write_bytes(b"not safetensors"), r"m\.safetensors: not a readable safetensors file \("),
])
def test_load_names_what_is_wrong(tmp_path, damage, match):
    json_path, st_path = _saved(tmp_path)
    damage(json_path, st_path)
    with pytest.raises(ValueError, match=match):
        load_artifact(tmp_path, "m", "K", ("a", "b"))


def test_expect_array_checks_presence_shape_and_finiteness():
    arrays = {"w": np.ones((2, 3)), "bad": np.array([1.0, np.inf])}
    assert expect_array(arrays, "w", (2, 3), "src") is arrays["w"]
    with pytest.raises(ValueError, match=r"^src: tensor 'v' missing$"):
        expect_array(arrays, "v", (2, 3), "src")
    with pytest.raises(ValueError, match=r"^src: tensor 'w' has shape \(2, 3\); expected \(3, 2\)$"):
        expect_array(arrays, "w", (3, 2), "src")
    with pytest.raises(ValueError, match=r"^src: tensor 'bad' has NaN or infinite values$"):
        expect_array(arrays, "bad", (2,), "src")


def test_saved_tensors_are_plain_safetensors(tmp_path):
    _, st_path = _saved(tmp_path)
    raw = load_file(st_path)  # readable without this package
    np.testing.assert_array_equal(raw["b"], [1.5])
    assert json.loads((tmp_path / "m.json").read_text())["kind"] == "K"
