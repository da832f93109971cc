"""Bad input to ``reconvla-ur5 run``: the loop configuration, the checkpoint folder and the SMD
artifact it names. Each case is one line on stderr naming the file and the field, exit 2, and
nothing written under ``--out`` (docs/conventions.md, "What bad input gets")."""

from __future__ import annotations

import json
import os
import re
import shutil

import numpy as np
import pytest
from safetensors.numpy import load_file as load_numpy
from safetensors.numpy import save_file as save_numpy
from safetensors.torch import load_file as load_torch
from safetensors.torch import save_file as save_torch
from support.cells import make_cell

from reconvla_ur5 import cli


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    return make_cell(tmp_path_factory.mktemp("cell"))


def run(config, out):
    return cli.main(["run", "--config", str(config), "--max-steps", "2", "--k", "2", "--quiet", "--out", str(out)])


def assert_refused(rc, err: str, *names: str, out) -> None:
    assert rc == 2 and err.startswith("reconvla-ur5 run: ") and err.count("\n") == 1, err
    assert all(name in err for name in names), (names, err)
    assert not out.exists()


# (the key's line in configs/sim.toml, its replacement, what the message names)
CONFIG_CASES = {
    "decision_dt_s inf": (r"^decision_dt_s = .*", "decision_dt_s = inf", "[loop] decision_dt_s"),
    "max_frame_age_s a string": (r"^max_frame_age_s = .*", 'max_frame_age_s = "0.25"', "[loop] max_frame_age_s"),
    "decision_timeout_s inf (no watchdog)": (r"^decision_timeout_s = .*", "decision_timeout_s = inf",
                                             "[loop] decision_timeout_s"),
    "halt_timeout_s inf": (r"^halt_timeout_s = .*", "halt_timeout_s = inf", "[loop] halt_timeout_s"),
    "workspace of 100 m": (r"^workspace_max_m = .*", "workspace_max_m = [100.0, 100.0, 100.0]",
                           "[safety] workspace_min_m/max_m"),
    "workspace min of -100 m": (r"^workspace_min_m = .*", "workspace_min_m = [-100.0, -100.0, -100.0]",
                                "[safety] workspace_min_m/max_m"),
    "max_step_m 10 m": (r"^max_step_m = .*", "max_step_m = 10.0", "[safety] max_step_m"),
    "max_step_m above 1 m/s": (r"^max_step_m = .*", "max_step_m = 0.2", "[safety] max_step_m"),
    "max_step_rad beyond pi": (r"^max_step_rad = .*", "max_step_rad = 4.0", "[safety] max_step_rad"),
    "envelope of 100 m": (r"^\[policy\]", "[safety.envelope]\nmax_radius_m = 100.0\n\n[policy]",
                          "[safety.envelope] max_radius_m"),
    "no cameras": (r"^cameras = .*", "cameras = []", "[loop] cameras"),
    "a camera twice": (r"^cameras = .*", 'cameras = ["scene", "scene"]', "[loop] cameras"),
    "a camera the policy reads left out": (r"^cameras = .*", 'cameras = ["scene"]', "[loop] cameras"),
    "k beyond the maximum": (r"^k = .*", "k = 1000", "[reliability] k"),
    "servo rate a string": (r"^rate_hz = .*", 'rate_hz = "125"', "[servo] rate_hz"),
    "tcp_offset NaN": (r"^tcp_offset = .*", "tcp_offset = [0.0, 0.0, nan, 0.0, 0.0, 0.0]", "[kinematics] tcp_offset"),
}


@pytest.mark.parametrize("pattern, line, names", CONFIG_CASES.values(), ids=CONFIG_CASES.keys())
def test_bad_config_values_are_one_line_errors(cell, tmp_path, capsys, pattern, line, names):
    text, n = re.subn(pattern, line, (cell / "sim.toml").read_text(), count=1, flags=re.MULTILINE)
    assert n == 1
    config = tmp_path / "bad.toml"
    config.write_text(text)
    rc = run(config, tmp_path / "out")
    assert_refused(rc, capsys.readouterr().err, f"{config}: {names}: expected", out=tmp_path / "out")


def _truncate(folder):
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])


def _random_bytes(folder):
    (folder / "model.safetensors").write_bytes(np.random.default_rng(0).bytes(4096))


def _nan_weight(folder):
    tensors = load_torch(folder / "model.safetensors")
    name = min(k for k in tensors if not k.startswith("normalizer."))
    tensors[name][...] = float("nan")
    save_torch(tensors, folder / "model.safetensors")


def _model_field(**fields):
    def edit(folder):
        data = json.loads((folder / "config.json").read_text())
        data["model"].update(fields)
        (folder / "config.json").write_text(json.dumps(data))
    return edit


def _random_config(folder):
    (folder / "config.json").write_bytes(b"\xff\xfe" + np.random.default_rng(0).bytes(256))


CHECKPOINT_CASES = {
    "truncated safetensors": (_truncate, "model.safetensors: not a readable safetensors file"),
    "random-byte safetensors": (_random_bytes, "model.safetensors: not a readable safetensors file"),
    "NaN weights": (_nan_weight, "model.safetensors: tensor(s)"),
    "random-byte config.json": (_random_config, "config.json: not valid JSON"),
    "num_steps 0": (_model_field(num_steps=0), "config.json 'model': num_steps: expected"),
    "num_steps a string": (_model_field(num_steps="10"), "config.json 'model': num_steps: expected"),
    "one vocabulary bucket": (_model_field(vocab_buckets=1), "config.json 'model': vocab_buckets: expected"),
}


@pytest.mark.parametrize("edit, names", CHECKPOINT_CASES.values(), ids=CHECKPOINT_CASES.keys())
def test_bad_checkpoints_are_one_line_errors(cell, tmp_path, capsys, edit, names):
    folder = tmp_path / "ckpt"
    shutil.copytree(cell / "ckpt", folder)
    edit(folder)
    config = tmp_path / "bad.toml"
    config.write_text((cell / "sim.toml").read_text().replace(str(cell / "ckpt"), str(folder)))
    rc = run(config, tmp_path / "out")
    assert_refused(rc, capsys.readouterr().err, f"{folder}{os.sep}{names}", out=tmp_path / "out")


def _smd_field(**fields):
    def edit(folder):
        data = json.loads((folder / "smd.json").read_text())
        data.update(fields)
        (folder / "smd.json").write_text(json.dumps(data))
    return edit


def _smd_tensor(name, change):
    def edit(folder):
        arrays = load_numpy(folder / "smd.safetensors")
        arrays[name] = change(arrays[name].copy())
        save_numpy(arrays, folder / "smd.safetensors")
    return edit


def _nearly_singular(chol):
    chol[3, 3] = 1e-300
    return chol


def _random_json(folder):
    (folder / "smd.json").write_bytes(b"\xff\xfe" + np.random.default_rng(0).bytes(256))


SMD_CASES = {
    "negative threshold": (_smd_field(threshold=-1.0), "smd.json: field 'threshold'"),
    "zero threshold": (_smd_field(threshold=0.0), "smd.json: field 'threshold'"),
    "NaN threshold": (_smd_field(threshold=float("nan")), "smd.json: field 'threshold'"),
    "random-byte smd.json": (_random_json, "smd.json: not valid JSON"),
    "NaN mean": (_smd_tensor("mean", lambda m: m * np.nan), "smd.safetensors: tensor 'mean'"),
    "not positive definite": (_smd_tensor("chol", lambda c: -c), "smd.safetensors: tensor 'chol'"),
    "numerically singular": (_smd_tensor("chol", _nearly_singular), "smd.safetensors: tensor 'chol'"),
}


@pytest.mark.parametrize("edit, names", SMD_CASES.values(), ids=SMD_CASES.keys())
def test_bad_smd_artifacts_are_one_line_errors(cell, tmp_path, capsys, edit, names):
    folder = tmp_path / "smd"
    shutil.copytree(cell / "smd", folder)
    edit(folder)
    config = tmp_path / "bad.toml"
    config.write_text((cell / "sim.toml").read_text().replace(str(cell / "smd"), str(folder)))
    rc = run(config, tmp_path / "out")
    assert_refused(rc, capsys.readouterr().err, f"{folder}{os.sep}{names}", out=tmp_path / "out")


def test_the_shipped_limits_leave_the_shipped_configs_alone(cell, tmp_path, capsys):
    """The good cell runs (the bounds refuse only what they should)."""
    assert run(cell / "sim.toml", tmp_path / "out") == 0
    assert (tmp_path / "out" / "summary.json").is_file()


def test_a_config_of_random_bytes_is_one_line_naming_it(tmp_path, capsys):
    config = tmp_path / "bytes.toml"
    config.write_bytes(os.urandom(256) + b"\xff\xfe")
    rc = run(config, tmp_path / "out")
    assert_refused(rc, capsys.readouterr().err, f"{config}: not valid TOML", out=tmp_path / "out")
