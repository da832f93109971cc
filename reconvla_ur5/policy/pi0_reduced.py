"""A reduced-size π0 with random weights, built with LeRobot's own classes, for tests and benches.

``build_reduced_pi0()`` gives the policy and its pre/post-processors in memory;
``save_pi0_checkpoint()`` writes them as a checkpoint folder that ``load_pi0`` reads offline:

    config.json, model.safetensors                     (LeRobot's PI0Policy.save_pretrained)
    policy_preprocessor.json, policy_postprocessor.json + their normaliser .safetensors
    tokenizer/                                          (a byte-level tokenizer built locally)
    reconvla_pi0_arch.json                              (the reduced sizes; absent = full size)
    reconvla_io.json                                    (our cameras/state/action mapping)

The tokenizer maps every UTF-8 byte to one token (plus <pad>, <eos>, <bos>, <unk>), built with
the ``tokenizers`` package, so nothing is downloaded. It stands in for PaliGemma's tokenizer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from reconvla_ur5.conventions import ACTION_DIM, STATE_DIM
from reconvla_ur5.files import atomic_folder
from reconvla_ur5.policy.pi0_arch import (
    ARCH_FILENAME,
    GemmaSize,
    Pi0Architecture,
    SiglipSize,
    build_pi0_policy,
)
from reconvla_ur5.policy.pi0_io import (
    IO_FILENAME,
    OUR_IMAGE_KEYS,
    TOKENIZER_DIRNAME,
    Pi0IOMap,
)

SPECIAL_TOKENS = ("<pad>", "<eos>", "<bos>", "<unk>")
BYTE_VOCAB_SIZE = len(SPECIAL_TOKENS) + 256

# Widths small enough for a fast CPU test; 224² images with 14-px patches keep the real
# π0's token layout (256 per camera), so the prefix/expert balance has the real structure.
REDUCED_ARCH = Pi0Architecture(
    vlm=GemmaSize(width=64, depth=2, mlp_dim=128, head_dim=8),
    expert=GemmaSize(width=32, depth=2, mlp_dim=64, head_dim=8),
    vision=SiglipSize(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                      num_attention_heads=2, patch_size=14),
    vocab_size=BYTE_VOCAB_SIZE,
)

# Plausible normalisation statistics for the sim cell (metres, radians, grip in [0, 1]).
_STATE_MEAN = (0.45, 0.0, 0.25, 0.0, 1.0, 0.0, 0.0, 0.5)
_STATE_STD = (0.1, 0.1, 0.1, 0.3, 0.1, 0.3, 0.3, 0.5)
_ACTION_MEAN = (0.0,) * 6 + (0.5,)
_ACTION_STD = (0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.5)


@dataclass
class Pi0Bundle:
    """A π0 policy with the processors and tokenizer that belong to it."""

    policy: object  # lerobot PI0Policy
    preprocessor: object  # lerobot PolicyProcessorPipeline
    postprocessor: object
    tokenizer: object  # transformers PreTrainedTokenizerFast
    arch: Pi0Architecture | None
    io_map: Pi0IOMap


def build_byte_tokenizer():
    """A byte-level tokenizer (one token per UTF-8 byte, ``<bos>`` prepended), built offline."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {token: i for i, token in enumerate(SPECIAL_TOKENS)}
    for char in sorted(pre_tokenizers.ByteLevel.alphabet()):
        vocab[char] = len(vocab)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.TemplateProcessing(
        single="<bos> $A", special_tokens=[("<bos>", vocab["<bos>"])])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>",
                                   bos_token="<bos>", unk_token="<unk>")


def make_pi0_processors(config, dataset_stats, tokenizer):
    """LeRobot's π0 pre/post-processors with ``tokenizer`` in place of PaliGemma's hub download."""
    import functools

    from lerobot.policies.pi0 import processor_pi0

    from reconvla_ur5.policy.pi0_arch import rebound

    with rebound(processor_pi0, TokenizerProcessorStep=functools.partial(processor_pi0.TokenizerProcessorStep,
                                                                          tokenizer=tokenizer)):
        return processor_pi0.make_pi0_pre_post_processors(config, dataset_stats)


def sim_pi0_config(image_size_px: int = 224, tokenizer_max_length: int = 64,
                   camera_keys: tuple[str, ...] = tuple(OUR_IMAGE_KEYS.values()),
                   device: str = "cpu", dtype: str = "float32"):
    """A ``PI0Config`` with the sim cell's features: two cameras, 8-D state, 7-D action."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0.configuration_pi0 import PI0Config

    images = {key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 128, 128))
              for key in camera_keys}
    return PI0Config(
        input_features={**images, "observation.state": PolicyFeature(
            type=FeatureType.STATE, shape=(STATE_DIM,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        image_resolution=(image_size_px, image_size_px),
        tokenizer_max_length=tokenizer_max_length, device=device, dtype=dtype)


def sim_dataset_stats() -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation statistics matching the sim cell's state/action conventions."""
    def stats(mean, std):
        return {"mean": torch.tensor(mean), "std": torch.tensor(std)}

    return {"observation.state": stats(_STATE_MEAN, _STATE_STD),
            "action": stats(_ACTION_MEAN, _ACTION_STD)}


def build_reduced_pi0(seed: int = 0, arch: Pi0Architecture = REDUCED_ARCH,
                      image_size_px: int = 224, tokenizer_max_length: int = 64) -> Pi0Bundle:
    """A reduced π0 (``arch``) with random weights from ``seed``, for the sim cell's features."""
    config = sim_pi0_config(image_size_px, tokenizer_max_length)
    torch.manual_seed(seed)
    policy = build_pi0_policy(config, arch)
    tokenizer = build_byte_tokenizer()
    pre, post = make_pi0_processors(policy.config, sim_dataset_stats(), tokenizer)
    return Pi0Bundle(policy=policy, preprocessor=pre, postprocessor=post, tokenizer=tokenizer,
                     arch=arch, io_map=Pi0IOMap(cameras=dict(OUR_IMAGE_KEYS)))


def save_pi0_checkpoint(bundle: Pi0Bundle, folder: Path) -> Path:
    """Write ``bundle`` as a checkpoint folder; built under a temporary name, then renamed."""
    folder = Path(folder)
    if folder.exists():
        raise FileExistsError(f"{folder}: already exists; choose a new checkpoint folder")
    with atomic_folder(folder) as tmp:
        bundle.policy.save_pretrained(tmp)
        bundle.preprocessor.save_pretrained(tmp)
        bundle.postprocessor.save_pretrained(tmp)
        bundle.tokenizer.save_pretrained(tmp / TOKENIZER_DIRNAME)
        if bundle.arch is not None:
            (tmp / ARCH_FILENAME).write_text(bundle.arch.to_json())
        (tmp / IO_FILENAME).write_text(bundle.io_map.to_json())
    return folder
