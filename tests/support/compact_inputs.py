"""Inputs for the compact policy's tests: twin-like observations and a small config."""

import numpy as np

from reconvla_ur5.policy.compact import CompactFlowConfig
from reconvla_ur5.policy.protocol import Observation

# Another shape than the shipped one (and 3 Euler steps: quicker to trace).
SMALL = CompactFlowConfig(image_size=32, conv_channels=(8, 16, 16), width=32, expert_layers=2,
                          heads=4, vocab_buckets=64, max_words=8, num_steps=3)


def scene_frame(seed: int, size: int = 128) -> np.ndarray:
    """A twin-like frame: a smooth floor and wall, a few flat-coloured boxes, a little noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    img = np.stack([90 + 60 * yy, 80 + 50 * yy + 20 * xx, 70 + 40 * xx], -1)
    for _ in range(4):
        y, x = rng.integers(0, size - 24, 2)
        h, w = rng.integers(8, 24, 2)
        img[y:y + h, x:x + w] = rng.integers(0, 256, 3)
    img += rng.normal(0, 3, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def observation(seed=0, noise_frames=False, **overrides):
    rng = np.random.default_rng(seed)
    frames = ({c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("scene", "wrist")}
              if noise_frames else {c: scene_frame(seed + i) for i, c in enumerate(("scene", "wrist"))})
    fields = dict(images=frames, state=np.array([0.45, 0.02, 0.28, 0.0, 1.0, 0.0, 0.0, 0.0]),
                  instruction="Move the red container near the blue bin")
    fields.update(overrides)
    return Observation(**fields)
