"""The compact policy's traced inference path against its eager modules (the reference).

The shipped checkpoint, real-size frames; no timing here (``bench/throughput.py`` times it).
The graphs do the eager operations on the same operands and match them bit for bit on the
machines seen so far; the tests allow 1e-5 (the issue's bound), so that a CPU whose kernels
round a reshaped product differently does not fail them.
"""

import copy
import pickle

import numpy as np
import pytest
import torch
from support.compact_inputs import SMALL, observation

from reconvla_ur5.files import REPO_ROOT
from reconvla_ur5.policy.compact import FAST_ENV, CompactFlowPolicy, InferenceGraphs
from reconvla_ur5.policy.protocol import Observation

CHECKPOINT = REPO_ROOT / "checkpoints" / "sim"
TOL = 1e-5
@pytest.fixture(scope="module")
def pair():
    """The shipped checkpoint twice: the traced graphs and the eager modules (its ONNX graphs
    are tests/policy/test_compact_onnx.py's)."""
    return (CompactFlowPolicy.from_checkpoint(CHECKPOINT, fast=True),
            CompactFlowPolicy.from_checkpoint(CHECKPOINT, fast=False))


def assert_close(a, b, tol=TOL):
    """Candidates equal within ``tol``: continuous action dims, grip exactly, latents."""
    np.testing.assert_allclose(a.actions, b.actions, rtol=0, atol=tol)
    np.testing.assert_allclose(a.latents, b.latents, rtol=0, atol=tol)


@pytest.mark.parametrize("k", [1, 10, 40])
def test_fast_equals_eager_on_the_shipped_checkpoint(pair, k):
    fast, eager = pair
    for obs in (observation(k), observation(k, noise_frames=True)):
        a = fast.sample(obs, k, torch.Generator().manual_seed(k))
        b = eager.sample(obs, k, torch.Generator().manual_seed(k))
        assert a.actions.shape == (k, 8, 7) and a.latents.shape == (k, 8, 128)
        assert a.latents.dtype == np.float32 and a.actions.dtype == np.float32
        assert {"prefix", "denoise", "total"} <= set(a.timings_s)
        assert_close(a, b)
    assert fast.graphs.builds >= 2 and eager.graphs.builds == 0
    # The graphs' own outputs (normalised actions, z_a, last velocity) against model.denoise.
    images, words, state = fast.observation_tensors(observation(k))
    noise = torch.randn((k, 8, 7), generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        prefix = fast.graphs.encode_prefix(fast.model, (images["scene"], images["wrist"]), words, state)
        got = fast.graphs.denoise(fast.model, prefix, noise)
    want = fast.model.denoise(fast.model.encode_prefix(images, words, state).expand(k), noise)
    for name in ("actions", "latents", "last_velocity"):  # normalised units, |x| up to ~4
        torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=TOL, atol=TOL)


def test_same_seed_same_result_across_k_in_sequence(pair):
    fast, eager = pair
    obs = observation(3)
    first = {}
    for k in (10, 1, 40, 3, 10, 1, 40):
        a = fast.sample(obs, k, torch.Generator().manual_seed(100 + k))
        if k in first:  # the same K again, after other shapes: bit for bit
            assert np.array_equal(a.actions, first[k].actions)
            assert np.array_equal(a.latents, first[k].latents)
        else:
            first[k] = a
            assert_close(a, eager.sample(obs, k, torch.Generator().manual_seed(100 + k)))
    assert set(fast.graphs._denoise) >= {1, 3, 10, 40}
    builds = fast.graphs.builds
    fast.sample(obs, 10, torch.Generator().manual_seed(0))
    assert fast.graphs.builds == builds  # cached per K


def test_one_graph_serves_every_instruction_length(pair):
    fast, eager = pair
    words = "move the red cube near the blue bowl please now quickly today".split()
    graphs = None
    for n in (0, 1, 5, 12, 13):  # none, some and all padding slots used (max_words = 12)
        obs = observation(4, instruction=" ".join(words[:n]))
        assert_close(fast.sample(obs, 10, torch.Generator().manual_seed(n)),
                     eager.sample(obs, 10, torch.Generator().manual_seed(n)))
        now = (fast.graphs._prefix[1], fast.graphs._denoise[10])
        assert graphs is None or all(a is b for a, b in zip(graphs, now, strict=True))
        graphs = now


def test_nan_inputs_behave_as_in_the_eager_model(pair):
    fast, eager = pair
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match=r"observation\.state: must be finite"):
        fast.sample(observation(state=np.full(8, np.nan)), 10, gen)
    # NaN noise in one candidate stays in that candidate, as it does eagerly.
    noise = torch.randn((5, 8, 7), generator=torch.Generator().manual_seed(2))
    noise[2, 3, 1] = float("nan")
    a, b = fast.sample_from_noise(observation(5), noise), eager.sample_from_noise(observation(5), noise)
    assert np.array_equal(np.isnan(a.actions), np.isnan(b.actions))
    assert np.array_equal(np.isnan(a.latents), np.isnan(b.latents))
    assert np.isnan(a.latents[2]).all() and not np.isnan(a.latents[[0, 1, 3, 4]]).any()
    np.testing.assert_allclose(a.actions, b.actions, rtol=0, atol=TOL)  # NaN == NaN here
    np.testing.assert_allclose(a.latents, b.latents, rtol=0, atol=TOL)


def test_checkpoint_round_trip_keeps_the_fast_path(pair, tmp_path):
    fast, eager = pair
    obs = observation(6)
    before = fast.sample(obs, 10, torch.Generator().manual_seed(6))
    fast.save(tmp_path / "ckpt")
    loaded = CompactFlowPolicy.from_checkpoint(tmp_path / "ckpt")  # fast by default
    assert loaded.fast
    after = loaded.sample(obs, 10, torch.Generator().manual_seed(6))
    assert loaded.graphs.builds == 2  # prefix + K = 10
    assert np.array_equal(before.actions, after.actions) and np.array_equal(before.latents, after.latents)
    assert_close(after, eager.sample(obs, 10, torch.Generator().manual_seed(6)))


def test_changed_weights_rebuild_the_graphs():
    torch.manual_seed(0)
    pol = CompactFlowPolicy(SMALL)
    ref = CompactFlowPolicy(SMALL, fast=False)
    obs = observation(7)

    def check():
        ref.model.load_state_dict(pol.model.state_dict())
        assert_close(pol.sample(obs, 4, torch.Generator().manual_seed(1)),
                     ref.sample(obs, 4, torch.Generator().manual_seed(1)))

    check()
    assert pol.graphs.builds == 2
    with torch.no_grad():  # an in-place update (optimiser step, EMA copy)
        pol.model.layers[0].mlp[0].weight.mul_(1.5)
    check()
    assert pol.graphs.builds == 4
    other = CompactFlowPolicy(SMALL).model  # load_state_dict (copy_ into the same tensors)
    pol.model.load_state_dict(other.state_dict())
    check()
    pol.model.action_out_proj.bias.data = torch.randn(7)  # .data swapped: no version bump
    check()
    pol.model.final_norm = torch.nn.LayerNorm(SMALL.width)  # a module replaced
    check()
    pol.model = other  # the model replaced
    check()
    assert pol.graphs.builds == 12


def test_hooks_eager_switch_and_env_var(pair, monkeypatch):
    fast, eager = pair
    obs = observation(8)
    builds = fast.graphs.builds
    seen = []
    hook = fast.model.action_out_proj.register_forward_hook(lambda m, i, o: seen.append(o.shape))
    try:  # a graph would skip the hook: the eager modules run while one is registered
        a = fast.sample(obs, 2, torch.Generator().manual_seed(0))
    finally:
        hook.remove()
    assert len(seen) == fast.config.num_steps and fast.graphs.builds == builds
    assert np.array_equal(a.actions, eager.sample(obs, 2, torch.Generator().manual_seed(0)).actions)
    fast.fast = False
    try:
        fast.sample(obs, 7, torch.Generator().manual_seed(0))
        assert 7 not in fast.graphs._denoise
    finally:
        fast.fast = True
    for value, expect in (("0", False), ("off", False), ("1", True), ("", True)):
        monkeypatch.setenv(FAST_ENV, value)
        assert CompactFlowPolicy(SMALL).fast is expect
    monkeypatch.setenv(FAST_ENV, "0")
    assert CompactFlowPolicy(SMALL, fast=True).fast


def test_fast_sampling_leaves_training_rng_threads_and_mode_alone():
    torch.manual_seed(0)
    pol = CompactFlowPolicy(SMALL)
    pol.model.train()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(5)
        pol.sample(observation(9), 3, torch.Generator().manual_seed(0))
        drawn = torch.rand(3)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    torch.manual_seed(5)
    assert torch.equal(drawn, torch.rand(3))  # building the graphs drew no global random numbers
    assert pol.model.training and pol.graphs.builds == 2
    # The training path stays eager and differentiable.
    images, words, state = pol.observation_tensors(observation(9))
    prefix = pol.model.encode_prefix(images, words, state).expand(2)
    loss = pol.model.flow_loss(prefix, torch.zeros(2, 8, 7), torch.randn(2, 8, 7), torch.rand(2))
    loss.backward()
    assert all(p.grad is not None for p in pol.model.layers.parameters())


def test_copies_and_pickles_carry_no_graphs():
    torch.manual_seed(0)
    pol = CompactFlowPolicy(SMALL)
    obs = observation(10)
    a = pol.sample(obs, 3, torch.Generator().manual_seed(0))
    for clone in (copy.deepcopy(pol), pickle.loads(pickle.dumps(pol))):
        assert isinstance(clone.graphs, InferenceGraphs) and clone.graphs.builds == 0
        b = clone.sample(obs, 3, torch.Generator().manual_seed(0))
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.latents, b.latents)


def test_a_failed_trace_falls_back_to_eager_with_a_warning(monkeypatch):
    torch.manual_seed(0)
    pol = CompactFlowPolicy(SMALL)
    ref = CompactFlowPolicy(SMALL, fast=False)
    ref.model.load_state_dict(pol.model.state_dict())

    def broken(*args, **kwargs):
        raise RuntimeError("no tracing here")

    monkeypatch.setattr(torch.jit, "trace", broken)
    obs = observation(11)
    with pytest.warns(RuntimeWarning, match="sampling eagerly.*no tracing here"):
        a = pol.sample(obs, 3, torch.Generator().manual_seed(0))
    assert np.array_equal(a.actions, ref.sample(obs, 3, torch.Generator().manual_seed(0)).actions)
    assert pol.graphs.failed and pol.graphs.builds == 0
    pol.sample(obs, 3, torch.Generator().manual_seed(0))  # stays eager, no second attempt


def test_a_loaded_run_policy_is_warmed_up_for_its_k(tmp_path):
    """A UR5 cell's decision watchdog is 1 s; tracing takes up to ~1.3 s on a loaded machine, so
    `load_policy` builds the configured K's graphs before the first decision. The shipped
    checkpoint has ONNX graphs (no tracing: ONNX Runtime serves it); a copy without them is
    traced at load."""
    import dataclasses
    import shutil

    from reconvla_ur5.control.build import load_policy
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.policy.compact import CONFIG_FILE, WEIGHTS_FILE
    from reconvla_ur5.policy.compact_onnx import OnnxCompactPolicy

    cfg = load_config()
    bare = tmp_path / "sim"
    bare.mkdir()
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        shutil.copy(CHECKPOINT / name, bare / name)
    obs = Observation({c: np.full((96, 128, 3), 90, np.uint8) for c in ("scene", "wrist")},
                      np.array([0.4, 0.1, 0.3, 0.0, 1.0, 0.0, 0.0, 0.0]), "put the wipes near the red cup", 0.0)
    shipped = load_policy(cfg)
    traced = load_policy(dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, checkpoint=bare)))
    assert isinstance(shipped, OnnxCompactPolicy) and isinstance(traced, CompactFlowPolicy)
    built = traced.graphs.builds
    assert built >= 2 and cfg.reliability.k in traced.graphs._denoise  # the prefix and the K loop
    traced.sample(obs, cfg.reliability.k, torch.Generator().manual_seed(1))
    assert traced.graphs.builds == built  # the first decision traced nothing
