"""LeRobot's own trainer (``lerobot-train``, in a subprocess, CPU, offline) fine-tunes the reduced π0
on demonstrations recorded through ``record-demos --robot ur5`` against the twin-server; the loop's ``[policy] kind = "pi0"`` loads what it wrote.

The recipe for the real π0 on a GPU host is docs/finetune-pi0.md; this is its smoke test.
"""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from reconvla_ur5.control.build import load_policy
from reconvla_ur5.control.config import DEFAULT_CONFIG, load_config
from reconvla_ur5.policy.pi0 import PREPROCESSOR_FILE, Pi0Adapter
from reconvla_ur5.policy.pi0_io import TOKENIZER_DIRNAME
from reconvla_ur5.policy.pi0_reduced import (
    build_reduced_pi0,
    save_pi0_checkpoint,
    sim_dataset_stats,
)
from reconvla_ur5.policy.protocol import Observation

RUNNER = Path(__file__).resolve().parents[1] / "support" / "lerobot_train_reduced.py"
K = 4


@pytest.fixture(scope="module")
def demos(arm_demos):
    """The set the tests train on: two episodes recorded through ``record-demos --robot ur5
    --teleop keyboard`` against the twin-server, as on an arm (tests/conftest.py)."""
    return arm_demos.root


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The starting checkpoint: the reduced π0 whose pre-processor names its tokenizer, as
    ``lerobot/pi0_base``'s names PaliGemma's (lerobot-train loads it by that name)."""
    folder = save_pi0_checkpoint(build_reduced_pi0(seed=0), tmp_path_factory.mktemp("base") / "pi0")
    path = folder / PREPROCESSOR_FILE
    processor = json.loads(path.read_text())
    (step,) = [s for s in processor["steps"] if s["registry_name"] == "tokenizer_processor"]
    step["config"]["tokenizer_name"] = str(folder / TOKENIZER_DIRNAME)
    path.write_text(json.dumps(processor, indent=2))
    return folder


def lerobot_train(base: Path, demos: Path, out: Path, *flags: str) -> list[float]:
    """Run lerobot-train (the recipe's flags, CPU) from ``base`` on ``demos`` into ``out``; the
    logged per-step losses."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1",
           "HF_ENDPOINT": "http://127.0.0.1:9",   # a closed port: any hub request fails at once
           "HF_LEROBOT_HOME": str(out.parent / "lerobot-home"), "CUDA_VISIBLE_DEVICES": "",
           "WANDB_MODE": "disabled"}
    cmd = [sys.executable, str(RUNNER), str(base),
           "--policy.type=pi0", f"--policy.pretrained_path={base}", "--policy.device=cpu",
           "--policy.push_to_hub=false", f"--dataset.repo_id=local/{demos.name}", f"--dataset.root={demos}",
           "--dataset.video_backend=pyav", f"--output_dir={out}", "--num_workers=0", "--log_freq=1",
           "--seed=0", *flags]
    proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, timeout=600)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    return [float(v) for v in re.findall(r" step:\d+ .*? loss:(\S+)", log)]


def observation(seed=0):
    rng = np.random.default_rng(seed)
    return Observation(images={c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("scene", "wrist")},
                       state=np.array([0.45, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.5]),
                       instruction="move the tissue box farther from the orange cup")


def loop_config(tmp_path, checkpoint):
    """configs/sim.toml with ``[policy] kind = "pi0"`` and ``checkpoint`` (as configs/ur5.toml)."""
    text = DEFAULT_CONFIG.read_text()
    old = 'kind = "compact"\ncheckpoint = "../checkpoints/sim"'
    assert old in text
    path = tmp_path / "cell.toml"
    path.write_text(text.replace(old, f'kind = "pi0"\ncheckpoint = "{checkpoint}"'))
    return load_config(path)


def check_fine_tuned(base: Path, demos: Path, out: Path, tmp_path, steps: int, peak_lr: float):
    """What every run must give: a checkpoint the loop's loader takes as LeRobot wrote it, started
    from ``base``, trained, normalised with the dataset's statistics; K differing candidates."""
    folder = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((folder.parent / "training_state" / "training_step.json").read_text())["step"] == steps
    assert not (folder / TOKENIZER_DIRNAME).exists()   # loaded as written: the tokenizer by its name
    policy = load_policy(loop_config(tmp_path, folder))
    assert isinstance(policy, Pi0Adapter) and policy.cameras == ("scene", "wrist")

    cands = policy.sample(observation(), K, torch.Generator().manual_seed(0))
    assert cands.actions.shape == (K, policy.chunk_size, 7) == (K, 50, 7)
    assert cands.latents.shape == (K, 50, policy.latent_dim) and policy.latent_dim == 32
    assert np.isfinite(cands.actions).all() and np.isfinite(cands.latents).all()
    assert ((cands.actions[..., 6] >= 0) & (cands.actions[..., 6] <= 1)).all()
    for i in range(1, K):
        assert not np.allclose(cands.actions[0], cands.actions[i])
        assert not np.allclose(cands.latents[0], cands.latents[i])

    # Trained from the base: most tensors moved, none by more than AdamW's steps allow (about
    # lr per step). A run that fell back to a random initialisation, as PI0Policy.from_pretrained
    # does when it cannot read the weights, would differ by the size of the weights themselves.
    start, tuned = load_file(str(base / "model.safetensors")), load_file(str(folder / "model.safetensors"))
    assert start.keys() == tuned.keys()
    moved = {k: float((tuned[k] - start[k]).abs().max()) for k in start}
    assert sum(d > 0 for d in moved.values()) > len(moved) // 2, moved
    assert max(moved.values()) < 1.5 * steps * peak_lr, moved

    # The un-normaliser the adapter applies is the dataset's (meta/stats.json), not the base's.
    stats = json.loads((demos / "meta" / "stats.json").read_text())["action"]
    mean, std = np.array(stats["mean"], np.float32), np.array(stats["std"], np.float32)
    assert not np.allclose(mean, sim_dataset_stats()["action"]["mean"].numpy())
    unit = torch.zeros(1, 1, 32)
    unit[..., :7] = 1.0
    np.testing.assert_allclose(policy.to_actions(unit)[0, 0, :6], (mean + std)[:6], rtol=1e-5, atol=1e-7)


def test_lerobot_train_a_few_steps_loads_and_samples(base, demos, tmp_path):
    losses = lerobot_train(base, demos, tmp_path / "run", "--steps=2", "--batch_size=2")
    assert len(losses) == 2 and all(math.isfinite(v) and v > 0 for v in losses)
    check_fine_tuned(base, demos, tmp_path / "run", tmp_path, steps=2, peak_lr=2.5e-5)  # π0's preset


def fixed_batch_loss(policy: Pi0Adapter, preprocessor, demos: Path) -> float:
    """π0's training loss (LeRobot's ``PI0Policy.forward``) on 8 fixed frames of ``demos``,
    pre-processed by ``preprocessor``, with the same noise and flow time on every call."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{demos.name}", root=demos, video_backend="pyav",
                        delta_timestamps={"action": [i / 10 for i in range(policy.chunk_size)]})
    batch = preprocessor(torch.utils.data.default_collate([ds[i] for i in range(0, len(ds), len(ds) // 8)][:8]))
    torch.manual_seed(0)   # PI0Policy.forward draws its noise and time from the global generator
    with torch.no_grad():
        loss, _ = policy._policy.forward(batch)
    return float(loss)


@pytest.mark.slow
@pytest.mark.timeout(900)   # 30 steps: about a minute on an idle 2-core machine, several when shared
def test_lerobot_train_lowers_the_loss_and_every_checkpoint_loads(base, demos, tmp_path):
    out = tmp_path / "run"
    losses = lerobot_train(base, demos, out, "--steps=30", "--batch_size=4", "--save_freq=15",
                           "--policy.optimizer_lr=1e-3")
    assert len(losses) == 30 and all(math.isfinite(v) for v in losses)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000015", "000030", "last"]
    check_fine_tuned(base, demos, out, tmp_path, steps=30, peak_lr=1e-3)
    tuned = load_policy(loop_config(tmp_path, out / "checkpoints" / "last" / "pretrained_model"))
    start = load_policy(loop_config(tmp_path, base))
    # Same frames, noise and time, normalised alike: the fine-tuned weights fit the demonstrations better.
    assert fixed_batch_loss(tuned, tuned._pre, demos) < 0.95 * fixed_batch_loss(start, tuned._pre, demos)
    halfway = load_policy(loop_config(tmp_path, out / "checkpoints" / "000015" / "pretrained_model"))
    assert np.isfinite(halfway.sample(observation(1), K, torch.Generator().manual_seed(1)).actions).all()
