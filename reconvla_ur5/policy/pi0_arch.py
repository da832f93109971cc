"""π0 architectures other than LeRobot's hard-coded full size, built with LeRobot's own classes.

LeRobot 0.6.1's ``PI0Config`` accepts only the ``gemma_2b``/``gemma_300m`` variants and
``PaliGemmaWithExpertModel`` hard-codes SigLIP-So400m, a 2048-wide projection and a 257152
vocabulary, with no parameter to change them. A smaller π0 (tests, benchmarks) is built by
rebinding, only while the model is constructed, three names that ``modeling_pi0`` looks up
at call time: ``get_gemma_config`` and the two model classes, whose configs are shrunk before
the original class is built. Nothing of LeRobot is copied; the modules are LeRobot's.

A checkpoint folder built this way carries ``reconvla_pi0_arch.json``; the loader rebuilds the
same architecture from it. A folder without that file is a standard full-size π0.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType

import torch

ARCH_FILENAME = "reconvla_pi0_arch.json"

# LeRobot's joint prefix/suffix attention (compute_layer_complete) reshapes with 8 heads.
_LEROBOT_NUM_HEADS = 8


@dataclass(frozen=True)
class GemmaSize:
    """One Gemma stack: the VLM's language model or the action expert."""

    width: int
    depth: int
    mlp_dim: int
    head_dim: int
    num_heads: int = _LEROBOT_NUM_HEADS
    num_kv_heads: int = 1


@dataclass(frozen=True)
class SiglipSize:
    """The SigLIP vision tower; its output is projected to the VLM width."""

    hidden_size: int
    intermediate_size: int
    num_hidden_layers: int
    num_attention_heads: int
    patch_size: int


@dataclass(frozen=True)
class Pi0Architecture:
    """Sizes of a π0 built from LeRobot's classes (the full size is LeRobot's default)."""

    vlm: GemmaSize
    expert: GemmaSize
    vision: SiglipSize
    vocab_size: int

    def __post_init__(self) -> None:
        for name, size in (("vlm", self.vlm), ("expert", self.expert)):
            if size.num_heads != _LEROBOT_NUM_HEADS:
                raise ValueError(f"{name}.num_heads must be {_LEROBOT_NUM_HEADS} "
                                 f"(LeRobot's π0 attention assumes it), got {size.num_heads}")
        if (self.vlm.head_dim, self.vlm.num_kv_heads) != (self.expert.head_dim,
                                                          self.expert.num_kv_heads):
            raise ValueError("expert head_dim and num_kv_heads must equal the VLM's (they share "
                             f"one attention): vlm {self.vlm}, expert {self.expert}")
        if self.vision.hidden_size % self.vision.num_attention_heads:
            raise ValueError(f"vision.hidden_size {self.vision.hidden_size} is not a multiple "
                             f"of vision.num_attention_heads {self.vision.num_attention_heads}")
        if self.vocab_size < 2:
            raise ValueError(f"vocab_size must be >= 2, got {self.vocab_size}")

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json_file(cls, path: Path) -> Pi0Architecture:
        """Read ``reconvla_pi0_arch.json``; a malformed file is a ValueError naming it."""
        try:
            raw = json.loads(Path(path).read_text())
            return cls(vlm=GemmaSize(**raw["vlm"]), expert=GemmaSize(**raw["expert"]),
                       vision=SiglipSize(**raw["vision"]), vocab_size=int(raw["vocab_size"]))
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path}: not a π0 architecture file (needs vlm, expert, vision, "
                             f"vocab_size): {err}") from err


def _gemma_config(size: GemmaSize):
    from lerobot.policies.pi0.modeling_pi0 import GemmaConfig

    return GemmaConfig(width=size.width, depth=size.depth, mlp_dim=size.mlp_dim,
                       num_heads=size.num_heads, num_kv_heads=size.num_kv_heads,
                       head_dim=size.head_dim)


@contextlib.contextmanager
def rebound(module: ModuleType, **names) -> Iterator[None]:
    """Bind ``module.<name> = value`` for each of ``names`` within the block, then restore the
    originals (also on error). Module globals are the only hook LeRobot's π0 constructors
    offer. The binding is process-wide: a π0 built in another thread meanwhile gets it too."""
    originals = {name: getattr(module, name) for name in names}
    try:
        for name, value in names.items():
            setattr(module, name, value)
        yield
    finally:
        for name, value in originals.items():
            setattr(module, name, value)


@contextlib.contextmanager
def pi0_architecture(arch: Pi0Architecture | None) -> Iterator[None]:
    """Within this block, ``PI0Policy(config)`` builds ``arch`` instead of the full size.

    ``None`` leaves LeRobot untouched (the full-size π0).
    """
    if arch is None:
        yield
        return
    from lerobot.policies.pi0 import modeling_pi0

    paligemma_cls = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    expert_cls = modeling_pi0.PiGemmaForCausalLM
    sizes = {"gemma_2b": _gemma_config(arch.vlm), "gemma_300m": _gemma_config(arch.expert)}

    def build_paligemma(config):
        vision = config.vision_config
        vision.hidden_size = arch.vision.hidden_size
        vision.intermediate_size = arch.vision.intermediate_size
        vision.num_hidden_layers = arch.vision.num_hidden_layers
        vision.num_attention_heads = arch.vision.num_attention_heads
        vision.patch_size = arch.vision.patch_size
        vision.projection_dim = arch.vlm.width
        config.text_config.vocab_size = arch.vocab_size
        config._vocab_size = arch.vocab_size  # noqa: SLF001 - LeRobot sets it the same way
        # Images enter as embeddings, never as placeholder ids; keep the id inside the table.
        config.image_token_index = arch.vocab_size - 1
        return paligemma_cls(config=config)

    def build_expert(config):
        config.vocab_size = arch.vocab_size
        return expert_cls(config=config)

    def gemma_config(variant: str):
        if variant not in sizes:
            raise ValueError(f"unknown Gemma variant {variant!r}; valid: {', '.join(sizes)}")
        return sizes[variant]

    with rebound(modeling_pi0, get_gemma_config=gemma_config,
                  PaliGemmaForConditionalGenerationWithPiGemma=build_paligemma,
                  PiGemmaForCausalLM=build_expert):
        yield


def read_architecture(folder: Path) -> Pi0Architecture | None:
    """The architecture recorded in a checkpoint folder, or None for the full-size π0."""
    path = Path(folder) / ARCH_FILENAME
    return Pi0Architecture.from_json_file(path) if path.exists() else None


def build_pi0_policy(config, arch: Pi0Architecture | None, device: str = "cpu"):
    """``PI0Policy(config)`` with random weights in ``arch`` (None: full size), built on ``device``.

    Building under ``torch.device(device)`` puts a full-size π0 straight onto the GPU instead
    of first initialising 4 B float32 parameters in host memory.
    """
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    with pi0_architecture(arch), torch.device(device):
        policy = PI0Policy(config)
    return policy.eval()
