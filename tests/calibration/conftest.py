"""Tiny demonstration sets and a randomly initialised compact policy for the calibration tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from reconvla_ur5.policy.compact import CompactFlowConfig, CompactFlowPolicy
from reconvla_ur5.policy.dataset import ACTION_KEY, IMAGE_KEY, STATE_KEY, demo_features, scheduling_kept
from reconvla_ur5.conventions import TOOL_DOWN_REFERENCE_XYZW, canonical_quat_xyzw

TASKS = ("move the red cube near the blue bin", "move the wipes near the red cup")


def write_demos(root: Path, episodes: int, length: int, seed: int = 0,
                drop: tuple[str, ...] = ()) -> tuple[Path, np.ndarray]:
    """A LeRobotDataset v3 with the sim cell's features at 32x32 (small, fast to encode);
    states vary in every component so their covariance is full rank, the quaternion near
    tool-down with the application's sign convention. ``drop`` removes
    features (bad-input tests). Returns the folder and the states (N, 8) in dataset order."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    features = {k: v for k, v in demo_features(image_hw=(32, 32)).items() if k not in drop}
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=10, root=root,
                               robot_type="ur5", features=features, use_videos=True,
                               video_backend="pyav")
    states = []
    for ep in range(episodes):
        pos = rng.uniform([0.3, -0.3, 0.1], [0.6, 0.3, 0.3])
        for i in range(length):
            q = canonical_quat_xyzw(rng.normal(TOOL_DOWN_REFERENCE_XYZW, 0.05))
            state = np.array([*pos, *q, rng.uniform()], np.float32)
            action = np.array([*rng.normal(0, 0.01, 6), float(i >= length // 2)], np.float32)
            frame = {STATE_KEY: state, ACTION_KEY: action, "task": TASKS[ep % 2]}
            for cam in ("scene", "wrist"):
                key = IMAGE_KEY.format(camera=cam)
                if key in features:
                    frame[key] = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
            ds.add_frame({k: v for k, v in frame.items() if k in features or k == "task"})
            states.append(state)
            pos = pos + action[:3]
        with scheduling_kept():
            ds.save_episode()
    with scheduling_kept():
        ds.finalize()
    return root, np.asarray(states, dtype=np.float64)


def tiny_policy(width: int = 16, seed: int = 0) -> CompactFlowPolicy:
    """A randomly initialised compact policy, small enough to sample in a millisecond."""
    torch.manual_seed(seed)
    return CompactFlowPolicy(CompactFlowConfig(image_size=16, conv_channels=(8,), chunk_size=2,
                                               width=width, expert_layers=1, heads=2,
                                               num_steps=2))


@pytest.fixture(scope="session")
def demos(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """12 episodes x 5 frames: enough for a 6/3/3 episode split."""
    return write_demos(tmp_path_factory.mktemp("demos") / "tiny", episodes=12, length=5)


@pytest.fixture(scope="session")
def policy_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("policy") / "ckpt"
    tiny_policy().save(folder)
    return folder


@pytest.fixture(scope="session")
def make_demos():
    """:func:`write_demos` for tests that need a set of their own (e.g. a missing feature)."""
    return write_demos


@pytest.fixture(scope="session")
def make_policy():
    """:func:`tiny_policy` for tests that need another width or seed."""
    return tiny_policy
