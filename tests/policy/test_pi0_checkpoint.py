"""π0 checkpoint folders: offline round trip, bf16, and bad input (files, shapes, cameras, text)."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from reconvla_ur5.policy.pi0 import Pi0Adapter, load_pi0
from reconvla_ur5.policy.pi0_reduced import build_reduced_pi0, save_pi0_checkpoint
from reconvla_ur5.policy.protocol import Observation

K = 3


@pytest.fixture(scope="module")
def bundle():
    return build_reduced_pi0(seed=1)


@pytest.fixture(scope="module")
def folder(bundle, tmp_path_factory):
    return save_pi0_checkpoint(bundle, tmp_path_factory.mktemp("pi0") / "reduced")


@pytest.fixture(scope="module")
def loaded(folder):
    return load_pi0(folder, device="cpu")


def observation(instruction="stack the green block on the blue one"):
    rng = np.random.default_rng(0)
    return Observation(
        images={name: rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
                for name in ("scene", "wrist")},
        state=np.array([0.5, 0.1, 0.25, 0.0, 1.0, 0.0, 0.0, 0.2]), instruction=instruction)


def copy_of(folder, tmp_path):
    return shutil.copytree(folder, tmp_path / "copy")


def test_round_trip_offline_gives_the_same_outputs(bundle, folder, no_network):
    in_memory = Pi0Adapter(bundle.policy, bundle.preprocessor, bundle.postprocessor,
                           bundle.io_map)
    reloaded = load_pi0(folder)  # no device given: CPU here, CUDA where present
    assert reloaded.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    if reloaded.device.type != "cpu":
        reloaded = load_pi0(folder, device="cpu")
    a = in_memory.sample(observation(), K, torch.Generator().manual_seed(5))
    b = reloaded.sample(observation(), K, torch.Generator().manual_seed(5))
    np.testing.assert_allclose(b.actions, a.actions, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.latents, a.latents, rtol=0, atol=1e-6)
    assert reloaded.io_map == bundle.io_map


def test_bfloat16_weights_sample_close_to_float32(folder, loaded):
    bf16 = load_pi0(folder, device="cpu", dtype="bfloat16")
    layer = bf16._policy.model.paligemma_with_expert.gemma_expert.model.layers[0]
    assert layer.mlp.up_proj.weight.dtype == torch.bfloat16
    a = loaded.sample(observation(), K, torch.Generator().manual_seed(8))
    b = bf16.sample(observation(), K, torch.Generator().manual_seed(8))
    assert b.actions.dtype == np.float32 and np.isfinite(b.actions).all()
    assert b.latents.shape == a.latents.shape
    # bf16 keeps ~3 significant digits: same candidates, not the same bits.
    scale = np.abs(a.actions).max(axis=(0, 1))
    assert (np.abs(b.actions - a.actions).max(axis=(0, 1)) < 0.02 * scale).all()


@pytest.mark.parametrize("name", ["config.json", "model.safetensors", "policy_preprocessor.json",
                                  "policy_postprocessor.json", "tokenizer/tokenizer.json",
                                  "policy_preprocessor_step_6_normalizer_processor.safetensors"])
def test_missing_file_is_named(folder, tmp_path, name):
    broken = copy_of(folder, tmp_path)
    (broken / name).unlink()
    with pytest.raises(FileNotFoundError, match=name.replace(".", r"\.")):
        load_pi0(broken, device="cpu")


def name_tokenizer(folder, name):
    path = folder / "policy_preprocessor.json"
    processor = json.loads(path.read_text())
    (step,) = [s for s in processor["steps"] if s["registry_name"] == "tokenizer_processor"]
    step["config"]["tokenizer_name"] = name
    path.write_text(json.dumps(processor))


def test_without_a_tokenizer_folder_the_named_tokenizer_is_read_offline(folder, loaded, tmp_path, no_network):
    # lerobot-train's checkpoints: no tokenizer/, the pre-processor names the one it used.
    moved = copy_of(folder, tmp_path)
    elsewhere = shutil.move(moved / "tokenizer", tmp_path / "named-tokenizer")
    name_tokenizer(moved, str(elsewhere))
    a = loaded.sample(observation(), K, torch.Generator().manual_seed(3))
    b = load_pi0(moved, device="cpu").sample(observation(), K, torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(b.actions, a.actions)


@pytest.mark.parametrize("name, message", [
    (None, r"tokenizer: missing, and .*policy_preprocessor\.json names no tokenizer"),
    ("reconvla/no-such-tokenizer", (r"tokenizer: missing, and the tokenizer 'reconvla/no-such-tokenizer' "
                                    r"that policy_preprocessor\.json names is not on this machine")),
    ("/no/such/folder", r"the tokenizer '/no/such/folder' that policy_preprocessor\.json names is not"),
])
def test_no_tokenizer_anywhere_is_named(folder, tmp_path, no_network, name, message):
    broken = copy_of(folder, tmp_path)
    shutil.rmtree(broken / "tokenizer")
    if name:
        name_tokenizer(broken, name)
    with pytest.raises(FileNotFoundError, match=message):
        load_pi0(broken, device="cpu")


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such checkpoint folder"):
        load_pi0(tmp_path / "absent", device="cpu")


def test_weights_of_another_architecture(folder, tmp_path):
    broken = copy_of(folder, tmp_path)
    arch = json.loads((broken / "reconvla_pi0_arch.json").read_text())
    arch["expert"]["mlp_dim"] = 96
    (broken / "reconvla_pi0_arch.json").write_text(json.dumps(arch))
    with pytest.raises(ValueError, match=r"model\.safetensors: tensor .*gemma_expert.*mlp.* "
                                         r"has shape"):
        load_pi0(broken, device="cpu")


@pytest.mark.parametrize("change, message", [
    ({"action_index": [0, 1, 2, 3, 4, 5, 9]}, r"action_index .* action of shape \(7,\)"),
    ({"state_index": [0, 1, 2, 3, 4, 5, 6, 8]}, r"state_index .* observation\.state of "
                                                r"shape \(8,\)"),
    ({"cameras": {"scene": "observation.images.top", "wrist": "observation.images.wrist"}},
     r"observation\.images\.top.* not in the checkpoint"),
    ({"action_scale": [1.0, 1.0]}, r"reconvla_io\.json: .*action_scale needs 7 entries"),
])
def test_io_map_that_does_not_fit_the_checkpoint(folder, tmp_path, change, message):
    broken = copy_of(folder, tmp_path)
    io = json.loads((broken / "reconvla_io.json").read_text()) | change
    (broken / "reconvla_io.json").write_text(json.dumps(io))
    with pytest.raises(ValueError, match=message):
        load_pi0(broken, device="cpu")


@pytest.mark.parametrize("change, message", [
    ({"state": np.zeros(6)}, r"observation\.state has shape \(6,\).*expected \(8,\)"),
    ({"state": np.array([0.5, 0, 0.2, 0, 1, 0, 0, np.nan])}, r"observation\.state is not finite"),
    ({"images": {"scene": np.zeros((64, 64, 4), np.uint8),
                 "wrist": np.zeros((64, 64, 3), np.uint8)}},
     r"observation\.images\['scene'\] is \(64, 64, 4\) uint8; expected an \(H, W, 3\) uint8"),
    ({"images": {"scene": np.zeros((64, 64, 3), np.float32),
                 "wrist": np.zeros((64, 64, 3), np.uint8)}}, r"\['scene'\] is .*float32"),
    ({"images": {"scene": np.zeros((64, 64, 3), np.uint8)}},
     r"no 'wrist' camera \(it feeds the checkpoint's observation\.images\.wrist\); "
     r"it has \['scene'\]"),
    ({"instruction": "   "}, r"observation\.instruction must be a non-empty string"),
])
def test_bad_observation_is_named(loaded, change, message):
    with pytest.raises(ValueError, match=message):
        loaded.sample(dataclasses.replace(observation(), **change), 1,
                      torch.Generator().manual_seed(0))


def test_instruction_too_long_for_the_tokenizer(loaded):
    # Byte tokenizer: <bos> + one token per byte + the newline LeRobot appends.
    limit = loaded.max_instruction_tokens
    fits = "a" * (limit - 2)
    loaded.sample(observation(fits), 1, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=rf"is {limit + 1} tokens .* at most {limit}"):
        loaded.sample(observation(fits + "a"), 1, torch.Generator().manual_seed(0))


def test_bad_k(loaded):
    with pytest.raises(ValueError, match="k must be a positive int"):
        loaded.sample(observation(), 0, torch.Generator())


def edit_json(path, change):
    path.write_text(json.dumps(json.loads(path.read_text()) | change))


@pytest.mark.parametrize("name, edit, message", [
    ("config.json", lambda p: edit_json(p, {"type": "act"}), r"config\.json: type is 'act'; "
                                                             r"expected 'pi0'"),
    ("config.json", lambda p: edit_json(p, {"chunk_size": "fifty"}),
     r"config\.json: not a LeRobot π0 config"),
    ("config.json", lambda p: p.write_text("{oops"), r"config\.json: not a JSON object"),
    ("reconvla_pi0_arch.json", lambda p: edit_json(p, {"vlm": 3}),
     r"reconvla_pi0_arch\.json: not a π0 architecture file"),
    ("reconvla_pi0_arch.json", lambda p: edit_json(p, {"expert": {
        "width": 32, "depth": 2, "mlp_dim": 64, "head_dim": 8, "num_heads": 4}}),
     r"reconvla_pi0_arch\.json: .*num_heads must be 8"),
    ("model.safetensors", lambda p: p.write_bytes(p.read_bytes()[:1000]),
     r"model\.safetensors: not a readable safetensors file"),
    ("reconvla_io.json", lambda p: p.write_text("[1, 2]"), r"reconvla_io\.json: not a π0 I/O map"),
])
def test_malformed_file_is_named(folder, tmp_path, name, edit, message):
    broken = copy_of(folder, tmp_path)
    edit(broken / name)
    with pytest.raises(ValueError, match=message):
        load_pi0(broken, device="cpu")


def test_weights_with_a_tensor_missing(folder, tmp_path):
    from safetensors.torch import load_file, save_file

    broken = copy_of(folder, tmp_path)
    tensors = load_file(broken / "model.safetensors")
    del tensors["model.action_out_proj.weight"]
    save_file(tensors, broken / "model.safetensors")
    with pytest.raises(ValueError, match=r"1 missing tensors \['model\.action_out_proj\.weight'\]"):
        load_pi0(broken, device="cpu")
