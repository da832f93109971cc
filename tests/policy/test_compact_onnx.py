"""The compact policy's ONNX Runtime path against its eager modules (the reference).

The shipped checkpoint carries its exported graphs; these tests check that they are the shipped
weights' (a retrain without a re-export fails here), that ``OnnxCompactPolicy`` samples within
the issue's 1e-5 of the eager model, that ``load_compact`` picks it only for a folder whose
graphs match its weights (a stale or broken export: a warning and the torch policy); that a run
through it imports no torch is tests/test_lazy_imports.py's. No timing here (``bench/throughput.py``).
"""

import shutil
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch
from support.compact_inputs import SMALL, observation

from reconvla_ur5.files import REPO_ROOT
from reconvla_ur5.policy import compact_onnx
from reconvla_ur5.policy.checkpoint import load_compact
from reconvla_ur5.policy.compact import CONFIG_FILE, WEIGHTS_FILE, CompactFlowPolicy
from reconvla_ur5.policy.compact_onnx import OnnxCompactPolicy
from reconvla_ur5.policy.noise import SeededNoise

CHECKPOINT = REPO_ROOT / "checkpoints" / "sim"
TOL = compact_onnx.TOLERANCE


@pytest.fixture(scope="module")
def pair():
    """The shipped checkpoint twice: through ONNX Runtime and the eager modules."""
    return OnnxCompactPolicy.open(CHECKPOINT), CompactFlowPolicy.from_checkpoint(CHECKPOINT, fast=False)


def normalised(policy, candidates):
    """Candidates' continuous action dims back in the model's normalised units (the grip is
    snapped to 0 / 1 and compared exactly)."""
    n = policy.normalizer
    return ((torch.from_numpy(candidates.actions) - n.action_mean) / n.action_std)[..., :6].numpy()


EAGER = CompactFlowPolicy.from_checkpoint(CHECKPOINT, fast=False)  # its normaliser for `normalised`


def assert_close(a, b, policy=EAGER):
    np.testing.assert_allclose(normalised(policy, a), normalised(policy, b), rtol=0, atol=TOL)
    np.testing.assert_array_equal(a.actions[..., 6], b.actions[..., 6])
    np.testing.assert_allclose(a.latents, b.latents, rtol=0, atol=TOL)


def bare_copy(tmp_path, name="ckpt"):
    """The shipped weights and config without the exported graphs."""
    folder = tmp_path / name
    folder.mkdir()
    for f in (CONFIG_FILE, WEIGHTS_FILE):
        shutil.copy(CHECKPOINT / f, folder / f)
    return folder


def test_the_shipped_graphs_are_the_shipped_weights():
    digest = compact_onnx.weights_digest(CHECKPOINT)
    for name in compact_onnx.EXPORT_FILES:
        meta = {p.key: p.value for p in onnx.load(str(CHECKPOINT / name)).metadata_props}
        assert meta == {"reconvla.format": compact_onnx.EXPORT_FORMAT, "reconvla.weights_digest": digest}, name


@pytest.mark.parametrize("k", [1, 10, 40])
def test_onnx_sampling_is_the_eager_model_within_1e5(pair, k):
    fast, eager = pair
    for seed in range(3):
        obs = observation(seed, noise_frames=seed == 2)
        a = fast.sample(obs, k, torch.Generator().manual_seed(seed))
        b = eager.sample(obs, k, torch.Generator().manual_seed(seed))
        assert_close(a, b)
        assert a.actions.shape == (k, 8, 7) and a.latents.shape == (k, 8, fast.latent_dim)
        assert set(a.timings_s) == {"prefix", "denoise", "total"} and a.timings_s["denoise"] > 0
        # the loop's torch-free noise: the same draws, within float rounding
        c = fast.sample(obs, k, SeededNoise(seed))
        assert_close(a, c)


def test_one_export_serves_every_instruction_and_a_seed_repeats(pair):
    fast, eager = pair
    for text in ("", "go", "Move the red container near the blue bin " * 3):
        obs = observation(4, instruction=text)
        assert_close(fast.sample(obs, 4, torch.Generator().manual_seed(1)),
                     eager.sample(obs, 4, torch.Generator().manual_seed(1)))
    obs = observation(5)
    a = fast.sample(obs, 10, SeededNoise(9))
    b = fast.sample(obs, 10, SeededNoise(9))
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.latents, b.latents)


def test_bad_input_is_refused_like_the_torch_policy(pair):
    fast, eager = pair
    obs = observation(0)
    for bad, match in ((observation(0, images={"scene": obs.images["scene"]}), "missing camera 'wrist'"),
                       (observation(0, state=np.zeros(7)), "expected shape \\(8,\\)"),
                       (observation(0, state=np.full(8, np.nan)), "must be finite"),
                       (observation(0, images={c: f[..., 0] for c, f in obs.images.items()}), "uint8 RGB")):
        for policy in pair:
            with pytest.raises(ValueError, match=match):
                policy.sample(bad, 2, SeededNoise(0))
    for policy in pair:
        with pytest.raises(ValueError, match="k must be a positive integer"):
            policy.sample(obs, 0, SeededNoise(0))


def test_load_compact_picks_onnx_only_for_matching_graphs(tmp_path, pair):
    _, eager = pair
    assert isinstance(load_compact(CHECKPOINT), OnnxCompactPolicy)
    obs = observation(8)
    ref = eager.sample(obs, 3, torch.Generator().manual_seed(3))
    stale = bare_copy(tmp_path, "stale")
    policy = CompactFlowPolicy.from_checkpoint(stale, fast=False)
    with torch.no_grad():
        policy.model.final_norm.bias.add_(0.1)
    policy.save(stale)
    for name in compact_onnx.EXPORT_FILES:  # the shipped weights' graphs beside other weights
        shutil.copy(CHECKPOINT / name, stale / name)
    with pytest.warns(RuntimeWarning, match="exported from other weights.*export-policy"):
        loaded = load_compact(stale)
    assert isinstance(loaded, CompactFlowPolicy)
    got = loaded.sample(obs, 3, torch.Generator().manual_seed(3))
    assert np.abs(got.latents - ref.latents).max() > 1e-3  # the new weights, not the stale graphs

    broken = bare_copy(tmp_path, "broken")
    for name in compact_onnx.EXPORT_FILES:
        (broken / name).write_bytes(b"not an onnx model")
    with pytest.warns(RuntimeWarning, match="cannot be loaded"):
        loaded = load_compact(broken)
    assert isinstance(loaded, CompactFlowPolicy)
    np.testing.assert_array_equal(loaded.sample(obs, 3, torch.Generator().manual_seed(3)).actions, ref.actions)
    assert isinstance(load_compact(bare_copy(tmp_path, "bare")), CompactFlowPolicy)


def test_the_eager_switch_also_turns_the_onnx_path_off(monkeypatch):
    monkeypatch.setenv("RECONVLA_COMPACT_FAST", "0")
    policy = load_compact(CHECKPOINT)
    assert isinstance(policy, CompactFlowPolicy) and not policy.fast
    monkeypatch.setenv("RECONVLA_COMPACT_FAST", "onnx")
    assert isinstance(load_compact(CHECKPOINT), OnnxCompactPolicy)


def test_saving_new_weights_removes_the_old_graphs(tmp_path):
    folder = bare_copy(tmp_path)
    for name in compact_onnx.EXPORT_FILES:
        shutil.copy(CHECKPOINT / name, folder / name)
    CompactFlowPolicy.from_checkpoint(folder, fast=False).save(folder)
    assert not any((folder / name).exists() for name in compact_onnx.EXPORT_FILES)


def test_export_of_another_shape_serves_every_k(tmp_path):
    torch.manual_seed(0)
    policy = CompactFlowPolicy(SMALL, fast=False)
    policy.save(tmp_path / "small")
    paths = compact_onnx.export(policy, tmp_path / "small")
    assert [p.name for p in paths] == list(compact_onnx.EXPORT_FILES)
    loaded = load_compact(tmp_path / "small")
    assert isinstance(loaded, OnnxCompactPolicy)
    obs = observation(9)
    for k in (1, 2, 7):
        assert_close(loaded.sample(obs, k, torch.Generator().manual_seed(k)),
                     policy.sample(obs, k, torch.Generator().manual_seed(k)), policy)


def test_an_export_off_the_model_is_refused_and_removed(tmp_path, monkeypatch):
    torch.manual_seed(0)
    policy = CompactFlowPolicy(SMALL, fast=False)
    policy.save(tmp_path / "small")
    real = compact_onnx.OnnxSampler.run

    def off(self, *args):  # a graph off by 1e-4, ten times the tolerance
        prefix_s, actions, latents, velocity = real(self, *args)
        return prefix_s, actions + 1e-4, latents, velocity

    monkeypatch.setattr(compact_onnx.OnnxSampler, "run", off)
    with pytest.raises(RuntimeError, match=r"differ from the model by 1.0\de-04 \(more than 1e-05\); not kept"):
        compact_onnx.export(policy, tmp_path / "small")
    assert not any((tmp_path / "small" / name).exists() for name in compact_onnx.EXPORT_FILES)


def test_export_policy_command(tmp_path):
    folder = bare_copy(tmp_path)
    cmd = [sys.executable, "-m", "reconvla_ur5.cli", "export-policy"]
    done = subprocess.run([*cmd, str(folder)], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "wrote inference_prefix.onnx, inference_denoise.onnx" in done.stdout
    assert isinstance(load_compact(folder), OnnxCompactPolicy)
    missing = subprocess.run([*cmd, str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120, check=False)
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1
    assert "does not exist" in missing.stderr
