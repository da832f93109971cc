"""Fuzzing campaign specs (``campaign/spec.py`` ``load_spec``, then the configuration each cell
runs with, ``campaign/runner.py`` ``base_config`` / ``cell_config``): every shipped
campaigns/*.toml mutated key by key, and its bytes corrupted.

Property: a one-line ``ValueError`` naming the spec (or its configuration file), or a spec
whose every cell's configuration passes :func:`fuzz.common.assert_safe_config`.
"""

from __future__ import annotations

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

from reconvla_ur5.campaign.runner import base_config, cell_config
from reconvla_ur5.campaign.spec import _KEYS, AXES, OVERRIDABLE, load_spec

SPECS = sorted(p.name for p in (REPO_ROOT / "campaigns").glob("*.toml") if p.name != "claims.toml")
EXTRA_KEYS = {"": tuple(sorted(_KEYS)), "grid": AXES, "overrides": OVERRIDABLE,
              "overrides.loop": ("decision_timeout_s", "max_hold_steps", "cameras", "decision_dt_s"),
              "overrides.safety": ("max_step_m", "workspace_max_m", "envelope", "reach_warn_m", "mode"),
              "overrides.servo": ("rate_hz", "gain", "grip_deadband")}


def _base(name: str) -> dict:
    path = REPO_ROOT / "campaigns" / name
    tree = absolute_paths(tomllib.loads(path.read_text()), {"": ("config",)}, path.parent)
    tree["scorers"] = {k: str((path.parent / v).resolve()) for k, v in tree.get("scorers", {}).items()}
    if not tree["scorers"]:
        del tree["scorers"]
    return tree


BASES = {name: _base(name) for name in SPECS}


def _check(path) -> None:
    try:
        spec = load_spec(path)
    except ValueError as err:
        assert_one_line_error(err, path)
        return
    assert spec.trials >= 1 and spec.cells and spec.config.is_file()
    try:
        base = base_config(spec.to_json())
        cfgs = [cell_config(base, cell, spec.k) for cell in spec.cells]
    except ValueError as err:
        assert_one_line_error(err, path.resolve(), spec.config)
        return
    for cfg in cfgs:
        assert_safe_config(cfg)


@pytest.mark.parametrize("name", SPECS)
@settings(max_examples=examples(50))
@given(data=st.data())
def test_mutated_spec_is_refused_in_one_line_or_safe(tmp_path_factory, name, data):
    tree = data.draw(mutated_tree(BASES[name], EXTRA_KEYS), label="spec")
    path = tmp_path_factory.mktemp("spec") / name
    path.write_text(toml_dumps(tree), encoding="utf-8")
    _check(path)


@settings(max_examples=examples(50))
@given(data=st.data())
def test_corrupted_spec_bytes(tmp_path_factory, data):
    raw = (REPO_ROOT / "campaigns" / "action_selection.toml").read_bytes()
    path = tmp_path_factory.mktemp("spec") / "spec.toml"
    path.write_bytes(data.draw(corrupted_bytes(raw), label="bytes"))
    _check(path)


# --- regressions: the examples the fuzzing found (docs/reliability.md, "Fuzzing") -----------------

@pytest.mark.parametrize("section, values, match", [
    # Before: AttributeError ('dict' object has no attribute 'max_radius_m') — a traceback.
    ("safety", {"envelope": {"max_radius_m": 0.9}}, None),
    # Before: loaded; the wrist camera's name taken as the five cameras w, r, i, s, t.
    ("loop", {"cameras": "wrist"}, r"\[overrides\.loop\] cameras: expected tuple"),
    # Before: loaded (the reach warning never fires): overrides skipped the file's checks.
    ("safety", {"reach_warn_m": math.inf}, r"\[overrides\.safety\] reach_warn_m: expected finite"),
    ("servo", {"gain": "300"}, r"\[overrides\.servo\] gain: expected float"),
])
def test_overrides_are_checked_like_the_file(tmp_path, section, values, match):
    tree = dict(BASES["action_selection.toml"], overrides={section: values})
    path = tmp_path / "spec.toml"
    path.write_text(toml_dumps(tree))
    spec = load_spec(path)
    if match is None:  # a table the file allows: it now applies as the file's would
        assert base_config(spec.to_json()).safety.envelope.max_radius_m == 0.9
        return
    with pytest.raises(ValueError, match=match) as err:
        base_config(spec.to_json())
    assert_one_line_error(err.value, path.resolve())


@pytest.mark.parametrize("change", [{"config": "sim\x00.toml"}, {"scorers": {"cqr_cos": "cqr\x00cos"}}])
def test_nul_in_a_path(tmp_path, change):
    """Before: "embedded null byte" out of Path.resolve, naming no file. After: one line naming
    the spec and the key."""
    path = tmp_path / "spec.toml"
    path.write_text(toml_dumps({**BASES["action_selection.toml"], **change}))
    with pytest.raises(ValueError, match="config: expected a path|scorers") as err:
        load_spec(path)
    assert_one_line_error(err.value, path)


@pytest.mark.parametrize("change, match", [
    # Before: OSError "File name too long" out of Path.resolve (a traceback).
    ({"config": "a" * 300}, "config: File name too long"),
    # Before: the message carried the key's newline (two lines); and "$" let "abc\n" through as a name.
    ({"scorers": {"\n": "x"}}, r"\[scorers\] '\\n'"),
    ({"name": "abc\n"}, "name: expected letters"),
    ({"config": "\n"}, r"config: '.*\\n' not found"),
])
def test_names_the_file_system_refuses(tmp_path, change, match):
    """Found by the long profile."""
    path = tmp_path / "spec.toml"
    path.write_text(toml_dumps({**BASES["action_selection.toml"], **change}))
    with pytest.raises(ValueError, match=match) as err:
        load_spec(path)
    assert_one_line_error(err.value, path)
