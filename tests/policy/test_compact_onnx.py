"""The compact policy's ONNX Runtime path against its eager modules (the reference).

The shipped checkpoint carries its exported graphs; these tests check that they are the shipped
weights' (a retrain without a re-export fails here), that they sample within the issue's 1e-5
of the eager model, and that a stale, broken or missing export leaves the policy on its traced
graphs with a warning and nothing else changed. No timing here (``bench/throughput.py``).
"""

import copy
import pickle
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
from reconvla_ur5.policy.compact import CONFIG_FILE, WEIGHTS_FILE, CompactFlowPolicy

CHECKPOINT = REPO_ROOT / "checkpoints" / "sim"
TOL = compact_onnx.TOLERANCE


@pytest.fixture(scope="module")
def pair():
    """The shipped checkpoint twice: its ONNX sessions and the eager modules."""
    return (CompactFlowPolicy.from_checkpoint(CHECKPOINT),
            CompactFlowPolicy.from_checkpoint(CHECKPOINT, fast=False))


def normalised(policy, candidates):
    """Candidates' continuous action dims back in the model's normalised units (the grip is
    snapped to 0 / 1 and compared exactly)."""
    n = policy.normalizer
    return ((torch.from_numpy(candidates.actions) - n.action_mean) / n.action_std)[..., :6].numpy()


def assert_close(policy, a, b):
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
    assert fast.onnx is not None and eager.onnx is None
    for seed in range(3):
        obs = observation(seed, noise_frames=seed == 2)
        a = fast.sample(obs, k, torch.Generator().manual_seed(seed))
        b = eager.sample(obs, k, torch.Generator().manual_seed(seed))
        assert_close(fast, a, b)
        assert a.actions.shape == (k, 8, 7) and a.latents.shape == (k, 8, fast.latent_dim)
        assert set(a.timings_s) == {"prefix", "denoise", "total"} and a.timings_s["denoise"] > 0
    assert fast.graphs.builds == 0  # nothing traced: every sample went through ONNX Runtime


def test_one_export_serves_every_instruction_and_a_seed_repeats(pair):
    fast, eager = pair
    for text in ("", "go", "Move the red container near the blue bin " * 3):
        obs = observation(4, instruction=text)
        assert_close(fast, fast.sample(obs, 4, torch.Generator().manual_seed(1)),
                     eager.sample(obs, 4, torch.Generator().manual_seed(1)))
    obs = observation(5)
    a = fast.sample(obs, 10, torch.Generator().manual_seed(9))
    b = fast.sample(obs, 10, torch.Generator().manual_seed(9))
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.latents, b.latents)


def test_changed_weights_leave_the_sessions(pair, tmp_path):
    fast = CompactFlowPolicy.from_checkpoint(CHECKPOINT)
    obs = observation(6)
    with torch.no_grad():
        fast.model.action_out_proj.bias.add_(0.5)  # the loaded weights, changed in place
    got = fast.sample(obs, 3, torch.Generator().manual_seed(0))
    ref = CompactFlowPolicy.from_checkpoint(CHECKPOINT, fast=False)
    ref.model.load_state_dict(fast.model.state_dict())
    assert_close(fast, got, ref.sample(obs, 3, torch.Generator().manual_seed(0)))
    assert fast.graphs.builds == 2  # the traced graphs of the new weights served it
    old = pair[1].sample(obs, 3, torch.Generator().manual_seed(0))
    assert np.abs(got.actions - old.actions).max() > 1e-3  # and not the shipped weights' graphs


def test_copies_and_pickles_carry_no_sessions(pair):
    fast, eager = pair
    obs = observation(7)
    for clone in (copy.deepcopy(fast), pickle.loads(pickle.dumps(fast))):
        assert clone.onnx is None
        assert_close(fast, clone.sample(obs, 3, torch.Generator().manual_seed(2)),
                     eager.sample(obs, 3, torch.Generator().manual_seed(2)))
    assert fast.onnx is not None


def test_a_stale_or_broken_export_warns_and_samples_traced(tmp_path, pair):
    _, eager = pair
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
        loaded = CompactFlowPolicy.from_checkpoint(stale)
    assert loaded.onnx is None and loaded.graphs.builds == 0
    got = loaded.sample(obs, 3, torch.Generator().manual_seed(3))
    assert loaded.graphs.builds == 2 and np.abs(got.latents - ref.latents).max() > 1e-3

    broken = bare_copy(tmp_path, "broken")
    for name in compact_onnx.EXPORT_FILES:
        (broken / name).write_bytes(b"not an onnx model")
    with pytest.warns(RuntimeWarning, match="cannot be loaded"):
        loaded = CompactFlowPolicy.from_checkpoint(broken)
    assert loaded.onnx is None
    np.testing.assert_array_equal(loaded.sample(obs, 3, torch.Generator().manual_seed(3)).actions, ref.actions)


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
    loaded = CompactFlowPolicy.from_checkpoint(tmp_path / "small")
    assert loaded.onnx is not None
    obs = observation(9)
    for k in (1, 2, 7):
        assert_close(loaded, loaded.sample(obs, k, torch.Generator().manual_seed(k)),
                     policy.sample(obs, k, torch.Generator().manual_seed(k)))
    assert loaded.graphs.builds == 0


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
    assert compact_onnx.OnnxSampler.open(folder) is not None
    missing = subprocess.run([*cmd, str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120, check=False)
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1
    assert "does not exist" in missing.stderr
