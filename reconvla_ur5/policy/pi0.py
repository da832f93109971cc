"""π0 behind our Policy protocol: LeRobot 0.6's ``PI0Policy`` with K shared-prefix candidates.

``load_pi0(folder)`` reads a local checkpoint folder fully offline (config.json,
model.safetensors, LeRobot's processor files and a ``tokenizer/`` folder, or the tokenizer
the pre-processor names, as in ``lerobot-train``'s output; see docs/pi0-adapter.md) onto
CUDA in bf16 when there is a GPU, else the CPU in float32.

``Pi0Adapter.sample(observation, k, generator)``:

1. maps the Observation through ``Pi0IOMap`` and the checkpoint's own pre-processor
   (tokenizer, normaliser);
2. runs the vision-language prefix once with ``use_cache=True`` and repeats its KV cache K
   times (``batch_repeat_interleave``), then integrates K noise draws from ``generator`` with
   LeRobot's Euler loop over ``denoise_step`` in one batch — the same numbers as
   batch-expanding the observation, without K prefixes;
3. captures z_a, the tensor entering ``action_out_proj`` at the last denoising step, with a
   forward pre-hook;
4. maps the chunk back through the checkpoint's post-processor and ``Pi0IOMap`` to our 7-D
   action ``[dx, dy, dz, drx, dry, drz, grip]`` (base frame, m / rad, grip in [0, 1]).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from reconvla_ur5.conventions import GRIP_INDEX, STATE_DIM
from reconvla_ur5.policy.noise import torch_normal
from reconvla_ur5.policy.pi0_arch import build_pi0_policy, read_architecture
from reconvla_ur5.policy.pi0_io import (
    IO_FILENAME,
    OUR_IMAGE_KEYS,
    TOKENIZER_DIRNAME,
    Pi0IOMap,
)
from reconvla_ur5.policy.protocol import Candidates, Generator, Observation

PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
REQUIRED_FILES = ("config.json", "model.safetensors", PREPROCESSOR_FILE, POSTPROCESSOR_FILE)
TOKENIZER_FILES = (f"{TOKENIZER_DIRNAME}/tokenizer_config.json", f"{TOKENIZER_DIRNAME}/tokenizer.json")


class Pi0Adapter:
    """A LeRobot π0 with its processors, sampling K candidates per call (the Policy protocol).

    ``chunk_size`` is the checkpoint's action horizon H; ``latent_dim`` the expert width L;
    ``cameras`` our camera names it reads (``io_map.cameras``).
    """

    def __init__(self, policy, preprocessor, postprocessor, io_map: Pi0IOMap,
                 where: str = "π0 policy") -> None:
        from lerobot.processor import TokenizerProcessorStep

        self._policy = policy.eval()
        self._pre = preprocessor
        self._post = postprocessor
        self.io_map = io_map
        self.cameras = tuple(io_map.cameras)
        config = policy.config
        self._state_dim = config.input_features["observation.state"].shape[0]
        self._action_dim = config.output_features["action"].shape[0]
        io_map.check_against(list(config.image_features), self._state_dim, self._action_dim,
                             where)
        steps = [s for s in preprocessor.steps if isinstance(s, TokenizerProcessorStep)]
        if len(steps) != 1:
            raise ValueError(f"{where}: the pre-processor needs exactly one tokenizer step, "
                             f"found {len(steps)}")
        self._tokenizer = steps[0].input_tokenizer
        self.max_instruction_tokens = steps[0].max_length
        self.device = torch.device(config.device)
        self.chunk_size = config.chunk_size
        self.latent_dim = policy.model.action_out_proj.in_features
        self._scale = torch.tensor(io_map.action_scale, dtype=torch.float32)
        self._offset = torch.tensor(io_map.action_offset, dtype=torch.float32)

    @classmethod
    def from_checkpoint(cls, folder: str | Path, **kwargs) -> Pi0Adapter:
        """Same as ``load_pi0(folder, **kwargs)``."""
        return load_pi0(folder, **kwargs)

    def reset(self) -> None:
        """No per-episode state lives here: every call samples a fresh chunk."""
        self._policy.reset()

    @torch.no_grad()
    def sample(self, observation: Observation, k: int, generator: Generator) -> Candidates:
        """Draw ``k`` chunks ``(k, H, 7)`` and their z_a ``(k, H, L)`` from one prefix."""
        if not isinstance(k, int | np.integer) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        start = time.perf_counter()
        batch = self.prepare(observation)
        noise = torch_normal(generator, (k, self.chunk_size, self._policy.config.max_action_dim)).to(self.device)
        prepared = time.perf_counter()
        chunk, z_a, timings = self.denoise(batch, noise)
        post_start = time.perf_counter()
        actions = self.to_actions(chunk)
        end = time.perf_counter()
        timings.update(preprocess=prepared - start, postprocess=end - post_start,
                       total=end - start)
        return Candidates(actions=actions, latents=z_a.cpu().numpy(), timings_s=timings)

    @torch.no_grad()
    def prepare(self, observation: Observation) -> dict[str, torch.Tensor]:
        """The checkpoint's pre-processed batch (size 1) for ``observation``; checks it first."""
        frame = {"observation.state": self._checkpoint_state(observation.state),
                 "task": self._checked_instruction(observation.instruction)}
        for camera, key in self.io_map.cameras.items():
            if camera not in observation.images:
                raise ValueError(f"observation.images has no {camera!r} camera (it feeds the "
                                 f"checkpoint's {key}); it has {sorted(observation.images)}")
            frame[key] = _image_chw(observation.images[camera], camera)
        return self._pre(frame)

    @torch.no_grad()
    def denoise(self, batch: dict[str, torch.Tensor], noise: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        """Shared-prefix sampling of ``noise.shape[0]`` chunks from a size-1 ``batch``.

        Returns the normalised chunk ``(K, H, max_action_dim)`` (before post-processing),
        z_a ``(K, H, L)`` from the last Euler step and the prefix/denoise seconds.
        """
        from lerobot.policies.common.flow_matching import euler_integrate
        from lerobot.policies.common.vla_utils import (
            make_att_2d_masks,
            prepare_attention_masks_4d,
        )
        from lerobot.utils.constants import (
            OBS_LANGUAGE_ATTENTION_MASK,
            OBS_LANGUAGE_TOKENS,
        )

        k = noise.shape[0]
        if batch["observation.state"].shape[0] != 1:
            raise ValueError(f"denoise takes one observation, got a batch of "
                             f"{batch['observation.state'].shape[0]}")
        model = self._policy.model
        start = self._now()
        images, img_masks = self._policy._preprocess_images(batch)  # noqa: SLF001
        state = self._policy.prepare_state(batch)
        prefix_embs, prefix_pad, prefix_att = model.embed_prefix(
            images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK])
        vlm = model.paligemma_with_expert.paligemma.model.language_model
        vlm.config._attn_implementation = "eager"  # noqa: SLF001 - as LeRobot's sample_actions
        _, cache = model.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(make_att_2d_masks(prefix_pad, prefix_att)),
            position_ids=torch.cumsum(prefix_pad, dim=1) - 1,
            past_key_values=None, inputs_embeds=[prefix_embs, None], use_cache=True)
        prefix_done = self._now()

        cache.batch_repeat_interleave(k)
        prefix_pad = prefix_pad.repeat_interleave(k, dim=0)
        state = state.repeat_interleave(k, dim=0)
        last_input: list[torch.Tensor] = []
        hook = model.action_out_proj.register_forward_pre_hook(
            lambda _module, args: _keep_last(last_input, args[0]))
        try:
            chunk = euler_integrate(
                lambda x_t, t: model.denoise_step(state=state, prefix_pad_masks=prefix_pad,
                                                  past_key_values=cache, x_t=x_t, timestep=t),
                noise, self._policy.config.num_inference_steps)
        finally:
            hook.remove()
        end = self._now()
        return chunk, last_input[0].float(), {"prefix": prefix_done - start,
                                              "denoise": end - prefix_done}

    def to_actions(self, chunk: torch.Tensor) -> np.ndarray:
        """Normalised chunk ``(K, H, max_action_dim)`` -> our actions ``(K, H, 7)``, float32.

        A non-finite candidate stays non-finite (the grip clip keeps NaN), so selection can
        pass it over and the safety layer refuse it; it is never turned into a valid number.
        """
        raw = self._post(chunk[:, :, : self._action_dim].float()).float().cpu()
        ours = raw[..., list(self.io_map.action_index)] * self._scale + self._offset
        ours[..., GRIP_INDEX] = ours[..., GRIP_INDEX].clamp(0.0, 1.0)
        return ours.numpy()

    def _checkpoint_state(self, state) -> torch.Tensor:
        state = np.asarray(state)
        if state.shape != (STATE_DIM,) or not np.issubdtype(state.dtype, np.number):
            raise ValueError(f"observation.state has shape {state.shape} ({state.dtype}); "
                             f"expected ({STATE_DIM},) numbers [x, y, z, qx, qy, qz, qw, grip]")
        if not np.isfinite(state).all():
            raise ValueError(f"observation.state is not finite: {state.tolist()}")
        out = torch.zeros(self._state_dim, dtype=torch.float32)
        out[list(self.io_map.state_index)] = torch.as_tensor(state, dtype=torch.float32)
        return out

    def _checked_instruction(self, instruction) -> str:
        if not isinstance(instruction, str) or not instruction.strip():
            raise ValueError(f"observation.instruction must be a non-empty string, "
                             f"got {instruction!r}")
        # LeRobot's π0 pre-processor appends a newline before tokenising; count it too.
        text = instruction if instruction.endswith("\n") else instruction + "\n"
        n_tokens = len(self._tokenizer(text)["input_ids"])
        if n_tokens > self.max_instruction_tokens:
            raise ValueError(f"observation.instruction is {n_tokens} tokens (with <bos> and the "
                             f"trailing newline); the checkpoint's tokenizer takes at most "
                             f"{self.max_instruction_tokens}: {instruction[:60]!r}")
        return instruction

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()


def _keep_last(store: list, tensor: torch.Tensor) -> None:
    store[:] = [tensor]


def _image_chw(image, camera: str) -> torch.Tensor:
    """Our ``(H, W, 3)`` uint8 frame -> LeRobot's ``(3, H, W)`` float32 in [0, 1]."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 \
            or image.shape[2] != 3:
        desc = f"{image.shape} {image.dtype}" if isinstance(image, np.ndarray) else type(image)
        raise ValueError(f"observation.images[{camera!r}] is {desc}; expected an (H, W, 3) "
                         f"uint8 RGB array")
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


def load_pi0(folder: str | Path, io_map: Pi0IOMap | None = None, device: str | None = None,
             dtype: str | None = None) -> Pi0Adapter:
    """Load a π0 checkpoint folder offline as a ``Pi0Adapter``.

    ``device`` defaults to CUDA when present, else CPU; ``dtype`` to ``bfloat16`` on CUDA and
    ``float32`` on the CPU. ``io_map`` defaults to the folder's ``reconvla_io.json``, else to
    the identity map when the checkpoint's cameras are ``observation.images.scene``/``wrist``.
    Missing files are FileNotFoundError, anything that does not fit a ValueError, each naming
    the file or field.
    """
    from draccus.utils import DraccusException
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    folder = Path(folder)
    _check_files(folder)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    dtype = dtype or ("bfloat16" if device.startswith("cuda") else "float32")
    config_path = folder / "config.json"
    try:
        policy_type = json.loads(config_path.read_text()).get("type")
    except (json.JSONDecodeError, AttributeError) as err:
        raise ValueError(f"{config_path}: not a JSON object: {err}") from err
    if policy_type != "pi0":
        raise ValueError(f"{config_path}: type is {policy_type!r}; expected 'pi0'")
    try:
        config = PreTrainedConfig.from_pretrained(folder, local_files_only=True)
    except (ValueError, KeyError, TypeError, DraccusException) as err:
        raise ValueError(f"{config_path}: not a LeRobot π0 config: {err}") from err
    config.device, config.dtype = device, dtype
    policy = build_pi0_policy(config, read_architecture(folder), device)
    _load_weights(policy, folder / "model.safetensors")

    tokenizer = _load_tokenizer(folder)
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(folder),
        preprocessor_overrides={"tokenizer_processor": {"tokenizer": tokenizer},
                                "device_processor": {"device": device}})
    if io_map is None:
        io_map = _default_io_map(folder, list(config.image_features))
    return Pi0Adapter(policy, pre, post, io_map, where=str(folder))


def _check_files(folder: Path) -> None:
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such checkpoint folder")
    required = REQUIRED_FILES + (TOKENIZER_FILES if (folder / TOKENIZER_DIRNAME).exists() else ())
    for name in required:
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name}: missing from the π0 checkpoint folder "
                                    f"(needs {', '.join(required)})")
    for name in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        try:
            steps = json.loads((folder / name).read_text())["steps"]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"{folder / name}: not a LeRobot processor file: {err!r}") from err
        for step in steps:
            state_file = step.get("state_file") if isinstance(step, dict) else None
            if state_file and not (folder / state_file).is_file():
                raise FileNotFoundError(f"{folder / state_file}: missing (named by {name}, "
                                        f"step {step.get('registry_name')})")


def _load_tokenizer(folder: Path):
    """The folder's ``tokenizer/``, else the tokenizer its pre-processor names, offline.

    ``lerobot-train`` writes no tokenizer into its checkpoints: its pre-processor names the
    one it trained with (``google/paligemma-3b-pt-224`` for π0), which is then read from the
    local Hugging Face cache (or a local folder of that name), never downloaded.
    """
    from transformers import AutoTokenizer

    if (folder / TOKENIZER_DIRNAME).exists():
        return AutoTokenizer.from_pretrained(folder / TOKENIZER_DIRNAME, local_files_only=True)
    path = folder / PREPROCESSOR_FILE
    names = [step.get("config", {}).get("tokenizer_name")
             for step in json.loads(path.read_text())["steps"]
             if isinstance(step, dict) and step.get("registry_name") == "tokenizer_processor"]
    if len(names) != 1 or not names[0]:
        raise FileNotFoundError(f"{folder / TOKENIZER_DIRNAME}: missing, and {path} names no "
                                f"tokenizer; put the tokenizer there (docs/pi0-adapter.md)")
    try:
        return AutoTokenizer.from_pretrained(names[0], local_files_only=True)
    except OSError as err:
        raise FileNotFoundError(f"{folder / TOKENIZER_DIRNAME}: missing, and the tokenizer "
                                f"{names[0]!r} that {path.name} names is not on this machine "
                                f"(a local folder or the Hugging Face cache); put it in "
                                f"tokenizer/ (docs/pi0-adapter.md)") from err


def _load_weights(policy, path: Path) -> None:
    """Load ``model.safetensors`` strictly (LeRobot's own loader warns and goes on)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        raw = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{path}: not a readable safetensors file: {err}") from err
    # The key fixes and "model." prefix that PI0Policy.from_pretrained applies; its warnings
    # about keys it leaves alone are noise here, the strict check below is what counts.
    logging.disable(logging.WARNING)
    try:
        fixed = policy._fix_pytorch_state_dict_keys(raw, policy.config)  # noqa: SLF001
    finally:
        logging.disable(logging.NOTSET)
    state = {key if key.startswith("model.") else f"model.{key}": value
             for key, value in fixed.items()}
    expected = policy.state_dict()
    for key, value in state.items():
        if key in expected and expected[key].shape != value.shape:
            raise ValueError(f"{path}: tensor {key} has shape {tuple(value.shape)}, the "
                             f"architecture of config.json needs {tuple(expected[key].shape)}")
    missing, unexpected = policy.load_state_dict(state, strict=False)
    loaded_ptrs = {expected[key].data_ptr() for key in state if key in expected}
    missing = [key for key in missing if expected[key].data_ptr() not in loaded_ptrs]
    if missing or unexpected:
        raise ValueError(f"{path}: does not match the architecture of config.json: "
                         f"{len(missing)} missing tensors {missing[:3]}, "
                         f"{len(unexpected)} unexpected {unexpected[:3]}")


def _default_io_map(folder: Path, image_keys: list[str]) -> Pi0IOMap:
    path = folder / IO_FILENAME
    if path.is_file():
        return Pi0IOMap.from_json_file(path)
    if set(OUR_IMAGE_KEYS.values()) <= set(image_keys):
        return Pi0IOMap(cameras=dict(OUR_IMAGE_KEYS))
    raise ValueError(f"{path}: missing, and the checkpoint's cameras {image_keys} are not ours "
                     f"({sorted(OUR_IMAGE_KEYS.values())}); write a reconvla_io.json "
                     f"(docs/pi0-adapter.md) or pass io_map")
