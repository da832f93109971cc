"""The compact flow-matching sim policy: sampling contract, π0's Euler scheme, z_a, checkpoints."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from reconvla_ur5.policy.compact import (CONFIG_FILE, WEIGHTS_FILE, CompactFlowConfig,
                                         CompactFlowPolicy, Normalizer, tokenize_instruction)
from reconvla_ur5.policy.protocol import Candidates, Observation, Policy

SMALL = CompactFlowConfig(image_size=32, conv_channels=(8, 16, 16), width=32, expert_layers=2,
                          heads=4, vocab_buckets=64, max_words=8)


def observation(seed=0, **overrides):
    rng = np.random.default_rng(seed)
    fields = dict(images={c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
                          for c in ("scene", "wrist")},
                  state=np.array([0.4, 0.1, 0.2, 0.0, 1.0, 0.0, 0.0, 0.5]),
                  instruction="Move the red container near the blue bin")
    fields.update(overrides)
    return Observation(**fields)


def random_normalizer(config, seed=1):
    g = torch.Generator().manual_seed(seed)
    return Normalizer(torch.randn(config.state_dim, generator=g),
                      torch.rand(config.state_dim, generator=g) + 0.1,
                      torch.randn(config.action_dim, generator=g) * 0.01,
                      torch.rand(config.action_dim, generator=g) * 0.05 + 0.01)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return CompactFlowPolicy(SMALL, random_normalizer(SMALL))


def test_default_policy_satisfies_protocol_and_shapes():
    torch.manual_seed(0)
    pol = CompactFlowPolicy()
    assert isinstance(pol, Policy)
    cand = pol.sample(observation(), 10, torch.Generator().manual_seed(0))
    assert isinstance(cand, Candidates)
    assert cand.actions.shape == (10, pol.chunk_size, 7) and cand.actions.dtype == np.float32
    assert cand.latents.shape == (10, pol.chunk_size, pol.latent_dim)
    assert cand.latents.dtype == np.float32 and pol.latent_dim == pol.config.width
    assert {"prefix", "denoise", "total"} <= set(cand.timings_s)
    assert np.all(np.isfinite(cand.actions)) and np.all(np.isfinite(cand.latents))
    assert set(np.unique(cand.actions[..., 6])) <= {0.0, 1.0}
    pol.reset()


def test_same_generator_seed_same_candidates_and_different_noise_differs(policy):
    obs = observation()
    a = policy.sample(obs, 5, torch.Generator().manual_seed(7))
    b = policy.sample(obs, 5, torch.Generator().manual_seed(7))
    c = policy.sample(obs, 5, torch.Generator().manual_seed(8))
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.latents, b.latents)
    assert not np.allclose(a.actions, c.actions)
    # Candidates of one call differ from one another (different noise rows).
    assert np.abs(a.actions[0] - a.actions[1]).max() > 1e-4


def test_shared_prefix_batch_equals_separate_calls(policy):
    obs = observation(3)
    noise = torch.randn((6, SMALL.chunk_size, SMALL.action_dim),
                        generator=torch.Generator().manual_seed(0))
    batched = policy.sample_from_noise(obs, noise)
    for i in range(6):
        single = policy.sample_from_noise(obs, noise[i:i + 1])
        np.testing.assert_allclose(batched.actions[i], single.actions[0], atol=1e-5)
        np.testing.assert_allclose(batched.latents[i], single.latents[0], atol=1e-5)
    # ... and equals batch-expanding the observation (the prefix computed K times).
    images, words, state = policy.observation_tensors(obs)
    expanded = policy.model.encode_prefix({c: v.expand(6, -1, -1, -1) for c, v in images.items()},
                                          words.expand(6, -1), state.expand(6, -1))
    res = policy.model.denoise(expanded, noise)
    np.testing.assert_allclose(policy.unnormalize_actions(res.actions).numpy(), batched.actions,
                               atol=1e-5)


def test_sample_draws_its_noise_from_the_generator(policy):
    obs = observation(4)
    gen = torch.Generator().manual_seed(11)
    drawn = policy.sample(obs, 3, gen)
    noise = torch.randn((3, SMALL.chunk_size, SMALL.action_dim),
                        generator=torch.Generator().manual_seed(11))
    assert np.array_equal(drawn.actions, policy.sample_from_noise(obs, noise).actions)


def test_euler_scheme_and_z_a_is_the_input_of_action_out_proj(policy):
    model = policy.model
    images, words, state = policy.observation_tensors(observation(5))
    prefix = model.encode_prefix(images, words, state).expand(4)
    noise = torch.randn((4, SMALL.chunk_size, SMALL.action_dim),
                        generator=torch.Generator().manual_seed(2))
    seen = []
    hook = model.action_out_proj.register_forward_pre_hook(lambda m, inp: seen.append(inp[0].clone()))
    try:
        res = model.denoise(prefix, noise)
    finally:
        hook.remove()
    assert len(seen) == SMALL.num_steps == 10
    assert torch.equal(seen[-1], res.latents)
    torch.testing.assert_close(model.action_out_proj(res.latents), res.last_velocity)
    # π0's scheme by hand: t = 1, 0.9, ..., 0.1; x <- x - 0.1 v(x, t).
    with torch.no_grad():
        x = noise.clone()
        for step in range(10):
            t = torch.full((4,), 1.0 - step / 10)
            x = x - 0.1 * model.velocity(prefix, x, t)
    torch.testing.assert_close(x, res.actions, atol=1e-5, rtol=1e-5)


def test_outputs_are_unnormalised_with_the_stored_statistics(policy):
    noise = torch.zeros((1, SMALL.chunk_size, SMALL.action_dim))
    images, words, state = policy.observation_tensors(observation(6))
    res = policy.model.denoise(policy.model.encode_prefix(images, words, state), noise)
    out = policy.sample_from_noise(observation(6), noise).actions[0]
    norm = policy.normalizer
    expect = (res.actions[0] * norm.action_std + norm.action_mean).numpy()
    np.testing.assert_allclose(out[:, :6], expect[:, :6], atol=1e-6)
    np.testing.assert_array_equal(out[:, 6], (expect[:, 6] > 0.5).astype(np.float32))
    clipped = CompactFlowPolicy(replace(SMALL, grip_threshold=None), policy.normalizer)
    clipped.model.load_state_dict(policy.model.state_dict())
    np.testing.assert_allclose(clipped.sample_from_noise(observation(6), noise).actions[0, :, 6],
                               np.clip(expect[:, 6], 0, 1), atol=1e-6)
    # The state is normalised with the stored mean/std before it enters the model.
    raw = observation(6).state
    np.testing.assert_allclose(state[0].numpy(),
                               (raw - norm.state_mean.numpy()) / norm.state_std.numpy(), rtol=1e-5)


def test_checkpoint_round_trip_is_exact(policy, tmp_path):
    policy.save(tmp_path / "ckpt", extra={"training": {"seed": 3}})
    loaded = CompactFlowPolicy.from_checkpoint(tmp_path / "ckpt")
    assert loaded.config == policy.config
    for key, value in policy.model.state_dict().items():
        assert torch.equal(value, loaded.model.state_dict()[key]), key
    for key, value in policy.normalizer.tensors().items():
        assert torch.equal(value, loaded.normalizer.tensors()[key]), key
    obs = observation(7)
    a = policy.sample(obs, 4, torch.Generator().manual_seed(5))
    b = loaded.sample(obs, 4, torch.Generator().manual_seed(5))
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.latents, b.latents)
    assert json.loads((tmp_path / "ckpt" / CONFIG_FILE).read_text())["training"] == {"seed": 3}
    assert not list((tmp_path / "ckpt").glob("*.tmp"))


def test_bad_checkpoints_name_what_is_wrong(policy, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CompactFlowPolicy.from_checkpoint(tmp_path / "nowhere")
    policy.save(tmp_path / "c")
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        broken = tmp_path / f"no-{name}"
        shutil.copytree(tmp_path / "c", broken)
        (broken / name).unlink()
        with pytest.raises(FileNotFoundError, match=name.replace(".", r"\.")):
            CompactFlowPolicy.from_checkpoint(broken)
    cfg = json.loads((tmp_path / "c" / CONFIG_FILE).read_text())
    cfg["model"]["width"] = 64  # weights no longer fit
    (tmp_path / "c" / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not match"):
        CompactFlowPolicy.from_checkpoint(tmp_path / "c")
    cfg["model"]["colour"] = 1
    (tmp_path / "c" / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="unknown field.*colour"):
        CompactFlowPolicy.from_checkpoint(tmp_path / "c")
    (tmp_path / "c" / CONFIG_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        CompactFlowPolicy.from_checkpoint(tmp_path / "c")


def test_bad_observations_name_the_field(policy):
    gen = torch.Generator().manual_seed(0)
    images = observation().images
    with pytest.raises(ValueError, match="missing camera 'wrist'"):
        policy.sample(observation(images={"scene": images["scene"]}), 2, gen)
    with pytest.raises(ValueError, match=r"observation\.state: expected shape \(8,\)"):
        policy.sample(observation(state=np.zeros(7)), 2, gen)
    with pytest.raises(ValueError, match=r"observation\.state: must be finite"):
        policy.sample(observation(state=np.full(8, np.nan)), 2, gen)
    with pytest.raises(ValueError, match=r"images\['scene'\].*uint8"):
        policy.sample(observation(images={**images, "scene": images["scene"].astype(float)}), 2, gen)
    with pytest.raises(ValueError, match="k must be a positive integer"):
        policy.sample(observation(), 0, gen)


def test_instruction_tokens_are_stable_and_order_aware():
    a = tokenize_instruction("Move the red cube near the blue bin", 1024, 12)
    b = tokenize_instruction("move the BLUE cube near the red bin!", 1024, 12)
    assert a.shape == (12,) and a.dtype == np.int64
    assert np.count_nonzero(a) == 8 and np.all(a[8:] == 0) and a.min() >= 0 and a.max() < 1024
    assert sorted(a[a > 0]) == sorted(b[b > 0]) and not np.array_equal(a, b)
    # crc32, not Python's salted hash: fixed values across processes.
    assert np.array_equal(a, tokenize_instruction("move the red cube near the blue bin", 1024, 12))


def test_sampling_runs_on_its_own_thread_count_and_restores_the_callers(policy):
    before = torch.get_num_threads()
    seen = []
    hook = policy.model.action_out_proj.register_forward_pre_hook(
        lambda m, inp: seen.append(torch.get_num_threads()))
    try:
        torch.set_num_threads(2)
        policy.sample(observation(), 2, torch.Generator().manual_seed(0))
        assert torch.get_num_threads() == 2 and set(seen) == {policy.num_threads} == {1}
    finally:
        hook.remove()
        torch.set_num_threads(before)


def test_loading_a_checkpoint_does_no_meta_arithmetic():
    """The size check builds the model on the meta device; random or arithmetic functions on
    meta tensors would import sympy and torch._dynamo (~2.5 s of every run's start-up). A fresh
    interpreter, as a run has."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys; from reconvla_ur5.policy.compact import CompactFlowPolicy; "
            "CompactFlowPolicy.from_checkpoint('checkpoints/sim'); print({'torch._dynamo', 'sympy'} & set(sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                         text=True, timeout=120, check=True)
    assert out.stdout.strip() == "set()", out.stderr


def test_initial_embeddings_are_drawn_as_torch_draws_them():
    # N(0, 0.02²) position and camera embeddings; the word embedding as nn.Embedding's own
    # initialiser (N(0, 1), its padding row zero), with the same values for the same seed.
    config = CompactFlowConfig(vocab_buckets=4096, max_words=512, width=64)
    torch.manual_seed(3)
    model = CompactFlowPolicy(config).model
    words = model.word_embedding.weight.detach()
    assert torch.equal(words[0], torch.zeros(64)) and model.word_embedding.padding_idx == 0
    assert words[1:].std().item() == pytest.approx(1.0, rel=0.02) and abs(words[1:].mean().item()) < 0.01
    for p in (model.word_pos, model.image_encoder.pos):
        assert p.std().item() == pytest.approx(0.02, rel=0.05)
    torch.manual_seed(0)
    reference = torch.nn.Embedding(50, 8, padding_idx=0).weight
    from reconvla_ur5.policy.compact import _normal_parameter

    torch.manual_seed(0)
    assert torch.equal(reference, _normal_parameter(50, 8, std=1.0, zero_row=0))
