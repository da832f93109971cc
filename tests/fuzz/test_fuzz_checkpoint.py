"""Fuzzing policy checkpoints (``policy/checkpoint.py`` ``load_checkpoint``, ``policy/compact.py``
``from_checkpoint``): checkpoints/sim with config.json's model sizes mutated, its bytes
corrupted, and model.safetensors' tensors replaced or its bytes corrupted.

Property: a one-line ``ValueError`` (or ``FileNotFoundError`` for a missing file, as
documented) naming the checkpoint's file, or a policy whose sizes are positive integers and
whose tensors are finite; the checkpoint's files are never changed by loading.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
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
from safetensors.torch import load_file, save_file

from reconvla_ur5.policy.checkpoint import load_checkpoint
from reconvla_ur5.policy.compact import (
    CHECKPOINT_FORMAT,
    CompactFlowConfig,
    CompactFlowPolicy,
)

SHIPPED = REPO_ROOT / "checkpoints" / "sim"
MODEL_KEYS = tuple(CompactFlowConfig.__dataclass_fields__)


@pytest.fixture(scope="module")
def weights():
    return load_file(SHIPPED / "model.safetensors")


def _copy(tmp_path_factory):
    dst = tmp_path_factory.mktemp("ckpt") / "sim"
    dst.mkdir()
    for name in ("config.json", "model.safetensors"):
        shutil.copy(SHIPPED / name, dst / name)
    return dst


def _check(folder, loader=CompactFlowPolicy.from_checkpoint) -> None:
    before = snapshot(folder)
    try:
        policy = loader(folder)
    except (ValueError, FileNotFoundError) as err:
        assert_one_line_error(err, folder)
    else:
        c = policy.config
        sizes = {name: getattr(c, name) for name in ("image_size", "chunk_size", "width", "expert_layers", "heads",
                                                      "mlp_ratio", "vocab_buckets", "max_words", "num_steps")}
        sizes.update({f"conv_channels[{i}]": v for i, v in enumerate(c.conv_channels)})
        for name, value in sizes.items():
            assert isinstance(value, int) and value >= 1, f"{name} = {value!r} loaded"
        assert all(torch.isfinite(p).all() for p in policy.model.state_dict().values())
        assert all(bool((s > 0).all()) for s in (policy.normalizer.state_std, policy.normalizer.action_std))
    assert snapshot(folder) == before, "loading changed the checkpoint's files"


def test_shipped_checkpoint_loads(tmp_path_factory):
    _check(_copy(tmp_path_factory))


@settings(max_examples=examples(20))
@given(data=st.data())
def test_mutated_config_json(tmp_path_factory, data):
    dst = _copy(tmp_path_factory)
    path = dst / "config.json"
    cfg = json.loads(path.read_text())
    small = {"format": cfg["format"], "model": cfg["model"]}  # the training record is not read
    tree = data.draw(mutated_tree(small, {"": ("format", "model", "training"), "model": MODEL_KEYS}), label="config")
    path.write_text(json.dumps(tree))
    _check(dst)


@settings(max_examples=examples(15))
@given(data=st.data())
def test_corrupted_config_bytes(tmp_path_factory, data):
    dst = _copy(tmp_path_factory)
    path = dst / "config.json"
    path.write_bytes(data.draw(corrupted_bytes(path.read_bytes()[:2000]), label="bytes"))
    # load_checkpoint first: it reads the format tag, then hands a compact one to from_checkpoint.
    # A corrupt tag would send it to π0's loader (LeRobot's import costs seconds), so only the
    # compact loader reads what no longer carries the compact tag.
    try:
        tagged = json.loads(path.read_bytes()).get("format") == CHECKPOINT_FORMAT
    except (ValueError, AttributeError, RecursionError):
        tagged = False
    _check(dst, load_checkpoint if tagged else CompactFlowPolicy.from_checkpoint)


@st.composite
def mutated_weights(draw, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = dict(tensors)
    for _ in range(draw(st.integers(1, 2))):
        name = draw(st.sampled_from(sorted(out)))
        t = out[name]
        kind = draw(st.sampled_from(("nan", "shape", "dtype", "delete", "extra", "zero_std")))
        if kind == "nan":
            t = t.float().clone()  # a copy (float() of a float32 tensor is itself), of a type that holds NaN
            t.view(-1)[draw(st.integers(0, t.numel() - 1))] = draw(st.sampled_from((float("nan"), float("inf"))))
        elif kind == "shape":
            shape = list(t.shape) or [1]
            i = draw(st.integers(0, len(shape) - 1))
            shape[i] = draw(st.sampled_from((1, shape[i] + 1, max(shape[i] - 1, 1))))
            t = torch.zeros(shape, dtype=t.dtype)
        elif kind == "dtype":
            t = t.to(draw(st.sampled_from((torch.float16, torch.bfloat16, torch.float64, torch.int32, torch.uint8))))
        elif kind == "delete":
            del out[name]
            continue
        elif kind == "extra":
            name, t = draw(st.sampled_from(("extra", "layers.9.weight"))), torch.zeros(2)
        else:
            name = draw(st.sampled_from(("normalizer.state_std", "normalizer.action_std")))
            t = out[name].clone()
            t[draw(st.integers(0, t.numel() - 1))] = draw(st.sampled_from((0.0, -1.0)))
        out[name] = t.contiguous()
    return out


@settings(max_examples=examples(15))
@given(data=st.data())
def test_mutated_weights(tmp_path_factory, weights, data):
    dst = _copy(tmp_path_factory)
    save_file(data.draw(mutated_weights(weights), label="weights"), dst / "model.safetensors")
    _check(dst)


@settings(max_examples=examples(10))
@given(data=st.data())
def test_corrupted_weights_bytes(tmp_path_factory, data):
    dst = _copy(tmp_path_factory)
    path = dst / "model.safetensors"
    raw = path.read_bytes()
    kind = data.draw(st.sampled_from(("head", "tail", "any")), label="where")
    # Most of the file is float data (any byte pattern is a float): corrupt the header more often.
    if kind == "head":
        raw = data.draw(corrupted_bytes(raw[:4096]), label="head") + raw[4096:]
    elif kind == "tail":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1), label="cut")]
    else:
        raw = data.draw(corrupted_bytes(raw), label="bytes")
    path.write_bytes(raw)
    _check(dst)


# --- regressions: the examples the fuzzing found (docs/reliability.md, "Fuzzing") -----------------

@pytest.mark.parametrize("field, value", [("vocab_buckets", 10**9), ("width", 2**20), ("expert_layers", 10**6),
                                          ("max_words", 2**63)])
def test_huge_sizes_allocate_nothing(tmp_path_factory, field, value):
    """Before: the model was built from config.json's sizes before the weights were compared,
    so ``vocab_buckets: 1e9`` asked torch for 512 GB (RuntimeError "can't allocate memory", or
    the machine swapping; 2**63 a TypeError out of torch; 1e6 expert layers minutes of building).
    After: the shapes are compared first, on torch's meta device, after a cheap count of layers."""
    dst = _copy(tmp_path_factory)
    cfg = json.loads((dst / "config.json").read_text())
    cfg["model"][field] = value
    (dst / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not match|out of range") as err:  # 2**63: torch has no such size
        CompactFlowPolicy.from_checkpoint(dst)
    assert_one_line_error(err.value, dst)


def test_normalizer_of_the_wrong_width(tmp_path_factory, weights):
    """Before: a normalizer tensor of the wrong length (3 for the 8-D state) loaded unchecked.
    After: a one-line ValueError at load, with the other shape checks."""
    dst = _copy(tmp_path_factory)
    save_file({**weights, "normalizer.state_mean": torch.zeros(3)}, dst / "model.safetensors")
    with pytest.raises(ValueError, match=r"normalizer\.state_mean") as err:
        CompactFlowPolicy.from_checkpoint(dst)
    assert_one_line_error(err.value, dst / "model.safetensors")


@pytest.mark.parametrize("text", ["[" * 20000 + "]" * 20000, "1" * 5000])
def test_config_json_beyond_the_parser(tmp_path_factory, text):
    """Before: RecursionError out of json (a traceback), or a ValueError naming no file (a
    5000-digit number). After: one line naming the file."""
    dst = _copy(tmp_path_factory)
    (dst / "config.json").write_text(text)
    for loader in (load_checkpoint, CompactFlowPolicy.from_checkpoint):
        with pytest.raises(ValueError) as err:
            loader(dst)
        assert_one_line_error(err.value, dst / "config.json")
