"""Fuzzing the loop configuration (``control/config.py`` ``load_config``): configs/sim.toml and
configs/ur5.toml mutated field by field, and their bytes corrupted.

Property: a one-line ``ValueError`` naming the file, or a configuration that passes
:func:`fuzz.common.assert_safe_config` (finite numbers, positive timeouts, workspace and
envelope within reach, …).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib

import pytest
from fuzz.common import (
    REPO_ROOT,
    absolute_paths,
    assert_one_line_error,
    assert_safe_config,
    corrupted_bytes,
    examples,
    mutated_tree,
    toml_dumps,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from reconvla_ur5.control.config import _SECTIONS, CameraConfig, load_config
from reconvla_ur5.robot.safety import Envelope

PATH_KEYS = {"policy": ("checkpoint",), "reliability": ("cqr", "smd")}
# Every key the file may hold, so that a mutation can also add a key the shipped file leaves out.
EXTRA_KEYS = {name: tuple(f.name for f in dataclasses.fields(cls)) for name, cls in _SECTIONS.items()}
EXTRA_KEYS["safety.envelope"] = tuple(f.name for f in dataclasses.fields(Envelope))
EXTRA_KEYS["cameras.scene"] = EXTRA_KEYS["cameras.wrist"] = tuple(f.name for f in dataclasses.fields(CameraConfig))
EXTRA_KEYS[""] = (*_SECTIONS, "cameras")


def _base(name: str) -> dict:
    path = REPO_ROOT / "configs" / name
    tree = absolute_paths(tomllib.loads(path.read_text()), PATH_KEYS, path.parent)
    tree.setdefault("safety", {})["envelope"] = {f.name: (list(v) if isinstance(v := getattr(Envelope(), f.name), tuple)
                                                           else v) for f in dataclasses.fields(Envelope)}
    return tree


BASES = {name: _base(name) for name in ("sim.toml", "ur5.toml")}


def _check(path) -> None:
    try:
        cfg = load_config(path)
    except ValueError as err:
        assert_one_line_error(err, path)
        return
    assert_safe_config(cfg)


@pytest.mark.parametrize("name", sorted(BASES))
def test_shipped_bases_load(tmp_path, name):
    """The unmutated trees (paths made absolute, the default envelope spelled out) load."""
    path = tmp_path / name
    path.write_text(toml_dumps(BASES[name]))
    assert_safe_config(load_config(path))


@pytest.mark.parametrize("name", sorted(BASES))
@settings(max_examples=examples(50))
@given(data=st.data())
def test_mutated_config_is_refused_in_one_line_or_safe(tmp_path_factory, name, data):
    tree = data.draw(mutated_tree(BASES[name], EXTRA_KEYS), label="config")
    path = tmp_path_factory.mktemp("cfg") / "loop.toml"
    path.write_text(toml_dumps(tree), encoding="utf-8")
    _check(path)


@settings(max_examples=examples(50))
@given(data=st.data())
def test_corrupted_config_bytes(tmp_path_factory, data):
    raw = (REPO_ROOT / "configs" / "sim.toml").read_bytes()
    path = tmp_path_factory.mktemp("cfg") / "loop.toml"
    path.write_bytes(data.draw(corrupted_bytes(raw), label="bytes"))
    _check(path)


# --- regressions: the examples the fuzzing found (docs/reliability.md, "Fuzzing") -----------------

@pytest.mark.parametrize("envelope", [
    {"min_z_m": math.nan},                  # check_sendable's `z < min_z_m` is never true: no floor
    {"min_z_m": -math.inf},
    {"min_z_m": -1e9},                      # finite, but the same: no floor within reach
    {"lookahead_s": [-math.inf, math.inf]},
    {"max_speed": math.inf},
    {"servo_time_s": [0.5, 0.001]},         # empty range: every servo target refused
])
def test_envelope_numbers_are_checked(tmp_path, envelope):
    """Before: ``[safety.envelope]`` beyond ``max_radius_m`` loaded unchecked (min_z_m = nan
    switched the envelope's z floor off). After: a one-line ValueError naming the key."""
    tree = BASES["sim.toml"]
    tree = {**tree, "safety": {**tree["safety"], "envelope": {**tree["safety"]["envelope"], **envelope}}}
    path = tmp_path / "loop.toml"
    path.write_text(toml_dumps(tree))
    with pytest.raises(ValueError, match=r"\[safety\.envelope\] " + next(iter(envelope))) as err:
        load_config(path)
    assert_one_line_error(err.value, path)


@pytest.mark.parametrize("section, key, value", [
    ("safety", "reach_warn_m", math.inf),          # the reach warning never fires
    ("safety", "joint_margin_warn_rad", math.nan),  # the joint-margin warning never fires
    ("safety", "shoulder_m", [0.0, 0.0, math.nan]),
    ("servo", "grip_deadband", math.inf),          # the gripper is never re-commanded
    ("robot", "rtde_frequency_hz", math.nan),
    ("cameras.scene", "fps", math.inf),
])
def test_non_finite_numbers_are_refused(tmp_path, section, key, value):
    """Before: these loaded (only some keys were checked for finiteness). After: any nan or
    inf in the file is a one-line ValueError naming the key (docs/conventions.md: numbers in
    the loop configuration must be finite)."""
    tree = _base("ur5.toml")
    table = tree
    for part in section.split("."):
        table = table.setdefault(part, {})
    table[key] = value
    path = tmp_path / "loop.toml"
    path.write_text(toml_dumps(tree))
    with pytest.raises(ValueError, match=rf"\[{section}\] {key}: expected finite numbers") as err:
        load_config(path)
    assert_one_line_error(err.value, path)


@pytest.mark.parametrize("text", ["x = " + "[" * 600 + "]" * 600, "x = " + "1" * 5000])
def test_toml_beyond_the_parser(tmp_path, text):
    """Before: ``x = [[[[…]]]]`` 600 deep raised RecursionError out of tomllib (a traceback); a
    5000-digit number a ValueError that named no file. After: "not valid TOML", one line
    naming the file."""
    path = tmp_path / "loop.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match="not valid TOML") as err:
        load_config(path)
    assert_one_line_error(err.value, path)


@pytest.mark.parametrize("section, key", [("policy", "checkpoint"), ("reliability", "cqr"), ("cameras.scene", "source")])
def test_nul_in_a_path(tmp_path, section, key):
    """Before (found by the long profile): a path with a NUL character (TOML's "\\u0000") was a
    ValueError "embedded null byte" out of Path.resolve, naming neither file nor key. After:
    one line naming both."""
    tree = _base("ur5.toml")
    table = tree
    for part in section.split("."):
        table = table.setdefault(part, {})
    table[key] = "ckpt\x00x"
    path = tmp_path / "loop.toml"
    path.write_text(toml_dumps(tree))
    with pytest.raises(ValueError, match=rf"\[{section}\] {key}: expected a path") as err:
        load_config(path)
    assert_one_line_error(err.value, path)


def test_path_too_long(tmp_path):
    """Before: OSError "File name too long" out of Path.is_file (a traceback) for a configuration
    file named beyond the file system's limit. After: one line naming the file."""
    with pytest.raises(ValueError, match="File name too long") as err:
        load_config(tmp_path / ("b" * 300))
    assert_one_line_error(err.value, tmp_path)
