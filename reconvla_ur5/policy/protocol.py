"""The policy contract: K candidate action chunks and their latents from one observation.

Action (7-D) and state (8-D) as :mod:`reconvla_ur5.conventions` states them (the state's
quaternion sign fixed against the tool-down reference, grip 0 open / 1 closed);
- latent ``z_a``: the action expert's hidden state entering its output projection at the
  last denoising step, one vector per action of the chunk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # torch is not imported at run time: the ONNX path samples without it
    import torch

    from reconvla_ur5.policy.noise import SeededNoise

    Generator = SeededNoise | torch.Generator
else:
    Generator = object  # a policy.noise.SeededNoise (the loop's) or a torch.Generator


@dataclass(frozen=True)
class Observation:
    """What the policy sees at one decision.

    ``images`` maps a camera name to an ``(H, W, 3)`` uint8 RGB frame; ``image_stamps_s``
    holds each frame's capture time on the loop's clock.
    """

    images: dict[str, np.ndarray]
    state: np.ndarray
    instruction: str
    stamp_s: float = 0.0
    image_stamps_s: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Candidates:
    """K action chunks drawn with different noise from one observation.

    ``actions`` is ``(K, H, 7)`` in the action convention above, ``latents`` is
    ``(K, H, L)``; ``timings_s`` holds at least ``prefix``, ``denoise`` and ``total``.
    """

    actions: np.ndarray
    latents: np.ndarray
    timings_s: dict[str, float]


class PolicyTimeout(TimeoutError):
    """A decision missed its deadline (a remote policy): the loop holds the arm and asks again."""


@runtime_checkable
class Policy(Protocol):
    """A flow-matching VLA policy: π0 on the real arm, the compact sim policy on the twin."""

    chunk_size: int
    latent_dim: int
    cameras: tuple[str, ...]  # the images every observation must hold

    def sample(self, observation: Observation, k: int, generator: Generator) -> Candidates:
        """Draw ``k`` chunks in one call; all noise comes from ``generator`` (a
        ``policy.noise.SeededNoise``, the loop's, or a ``torch.Generator``: the same stream,
        ``policy.noise.normal`` draws from either)."""
        ...

    def reset(self) -> None:
        """Forget any per-episode state."""
        ...
