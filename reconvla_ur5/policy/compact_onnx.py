"""The compact policy's sampling graphs exported to ONNX and run by ONNX Runtime.

Why: at ~1 M parameters a K = 10 sample is ~1.25 GFLOP of 80-row products; TorchScript's
interpreter runs them through ATen one operation at a time, ONNX Runtime in one C++ pass over
the graph with its MLAS kernels on weights packed once per session. On this project's 2-core
machine it samples K = 10 in about 0.85× the traced graphs' time, 0.56–0.58× the eager
modules' (``bench/throughput.py``, ``docs/bench-throughput.md``).

Two graphs, as the traced path has them (``policy.compact``): the prefix of one observation
(``_PrefixGraph``: frames, words, state → each layer's cross-attention keys and values and the
additive padding mask) and the Euler loop (``_EulerLoop``: noise ``(K, H, A)`` and the prefix →
normalised actions and ``z_a``), K a dynamic axis, so one file serves every K. They sit in the
checkpoint folder as ``inference_prefix.onnx`` and ``inference_denoise.onnx``, written by
``export`` (``reconvla-ur5 train-policy`` writes them with every checkpoint; ``reconvla-ur5
export-policy`` for an existing one). Each records the digest of the weights and model sizes it
was made from; ``OnnxSampler.open`` uses the files only while that digest matches the folder's
``model.safetensors`` and ``config.json``, and otherwise says so (the torch policy, with its
traced graphs, then serves the folder). The outputs agree with the eager model within 1e-5
(``tests/policy/test_compact_onnx.py``); they are not bit-identical (ORT's kernels round
differently).

``OnnxCompactPolicy`` is the policy a loop gets for such a checkpoint
(``policy.checkpoint.load_compact``): the Policy protocol on the two sessions, with the
pre-processing of ``policy.compact_config`` and the checkpoint's normalisation statistics.
Exporting needs ``torch`` and ``onnx``; sampling only ``onnxruntime`` and numpy — a ``run``
on the twin imports no torch (its noise comes from ``policy.noise.SeededNoise``).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

PREFIX_FILE, DENOISE_FILE = "inference_prefix.onnx", "inference_denoise.onnx"
EXPORT_FILES = (PREFIX_FILE, DENOISE_FILE)
EXPORT_FORMAT = "reconvla-compact-onnx/1"
OPSET = 20  # the first with a Gelu operator: one kernel where 17 spelled it out in five nodes
TOLERANCE = 1e-5  # largest difference from the eager model (normalised actions, z_a) an export may have
_DIGEST_KEY, _FORMAT_KEY = "reconvla.weights_digest", "reconvla.format"


def weights_digest(folder: str | Path) -> str:
    """sha256 over the checkpoint's weights file and its model sizes (canonical JSON): what an
    export was made from. ``num_steps`` is a size but not a weight, hence both."""
    from reconvla_ur5.policy.compact_config import CONFIG_FILE, WEIGHTS_FILE

    folder = Path(folder)
    model = json.loads((folder / CONFIG_FILE).read_text()).get("model")
    digest = hashlib.sha256((folder / WEIGHTS_FILE).read_bytes())
    digest.update(json.dumps(model, sort_keys=True).encode())
    return digest.hexdigest()


def export(policy, folder: str | Path) -> tuple[Path, Path]:
    """Write the two graphs of ``policy`` (saved in ``folder``) next to its weights.

    The policy must be the one in ``folder`` (``CompactFlowPolicy.save`` first): the digest
    is taken from the files. Each file is written to a temporary name, then renamed.
    """
    import io

    import onnx
    import torch

    from reconvla_ur5.policy.compact import _EulerLoop, _PrefixGraph

    folder = Path(folder)
    digest = weights_digest(folder)
    cfg = policy.config
    images = tuple(torch.zeros(1, 3, cfg.image_size, cfg.image_size, dtype=torch.uint8)
                   for _ in cfg.cameras)
    words = torch.zeros(1, cfg.max_words, dtype=torch.int64)
    state = torch.zeros(1, cfg.state_dim)
    noise = torch.zeros(2, cfg.chunk_size, cfg.action_dim)
    model = policy.model
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's tracer and deprecation warnings
        prefix_graph = _PrefixGraph(model).eval()
        prefix = prefix_graph(images, words, state)
        n_kv = len(prefix) - 1
        kv_names = [f"{kind}{i}" for i in range(n_kv // 2) for kind in ("k", "v")]
        graphs = {
            PREFIX_FILE: (prefix_graph, (images, words, state),
                          [*cfg.cameras, "words", "state_norm"], [*kv_names, "mask"], None),
            DENOISE_FILE: (_EulerLoop(model).eval(), (noise, prefix),
                           ["noise", *kv_names, "mask"], ["actions_norm", "latents", "velocity"],
                           {"noise": {0: "k"}, "actions_norm": {0: "k"}, "latents": {0: "k"},
                            "velocity": {0: "k"}}),
        }
        paths = []
        for name, (module, args, inputs, outputs, axes) in graphs.items():
            buf = io.BytesIO()
            torch.onnx.export(module, args, buf, dynamo=False, opset_version=OPSET,
                              input_names=inputs, output_names=outputs, dynamic_axes=axes)
            proto = onnx.load_from_string(buf.getvalue())
            for key, value in ((_FORMAT_KEY, EXPORT_FORMAT), (_DIGEST_KEY, digest)):
                entry = proto.metadata_props.add()
                entry.key, entry.value = key, value
            path = folder / name
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_bytes(proto.SerializeToString())
            os.chmod(tmp, 0o644)
            paths.append((tmp, path))
    for tmp, path in paths:
        os.replace(tmp, path)
    try:
        check(policy, OnnxSampler(folder))
    except Exception:
        for _, path in paths:
            path.unlink(missing_ok=True)
        raise
    return tuple(path for _, path in paths)


def check(policy, sampler: OnnxSampler, k: int = 3, seed: int = 0) -> float:
    """The largest difference between the sampler's and the eager model's normalised actions
    and ``z_a`` on a random observation (frames, state, words) and ``k`` noises; a
    ``RuntimeError`` above ``TOLERANCE``. What ``export`` runs on every file it writes."""
    import torch

    cfg = policy.config
    rng = np.random.default_rng(seed)
    images = tuple(rng.integers(0, 256, (1, 3, cfg.image_size, cfg.image_size), dtype=np.uint8)
                   for _ in cfg.cameras)
    words = np.zeros((1, cfg.max_words), np.int64)
    words[0, :3] = rng.integers(1, cfg.vocab_buckets, 3)
    state = rng.standard_normal((1, cfg.state_dim)).astype(np.float32)
    noise = rng.standard_normal((k, cfg.chunk_size, cfg.action_dim)).astype(np.float32)
    _, actions, latents, _ = sampler.run(images, words, state, noise)
    with torch.no_grad():
        prefix = policy.model.encode_prefix(
            dict(zip(cfg.cameras, map(torch.from_numpy, images), strict=True)),
            torch.from_numpy(words), torch.from_numpy(state))
        ref = policy.model.denoise(prefix.expand(k), torch.from_numpy(noise))
    worst = max(float(np.abs(actions - ref.actions.numpy()).max()),
                float(np.abs(latents - ref.latents.numpy()).max()))
    if not worst <= TOLERANCE:
        raise RuntimeError(f"{sampler.folder}: the exported graphs differ from the model by {worst:.2e} "
                           f"(more than {TOLERANCE:.0e}); not kept")
    return worst


class OnnxSampler:
    """The two exported graphs in ONNX Runtime sessions on one thread.

    ``run(images, words, state_norm, noise)`` → ``(prefix_s, actions_norm, latents,
    last_velocity)``, ``prefix_s`` the prefix graph's seconds; images
    a tuple of ``(1, 3, S, S)`` uint8 arrays in the config's camera order, words ``(1, W)``
    int64, state ``(1, 8)`` float32 normalised, noise ``(K, H, A)`` float32.
    """

    def __init__(self, folder: str | Path):
        import onnxruntime as ort

        self.folder = Path(folder)
        opts = ort.SessionOptions()
        # One thread, like the torch paths (the policy pins one): the host's cores belong to the
        # twin, the loop and other trials. No spinning: an idle spinning pool steals a core.
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        # Basic optimisations only (constant folding, redundant nodes): the extended and full
        # levels fuse layer norm, GELU and attention into kernels that drift up to 1.7e-5 from
        # the eager z_a over the ten steps, at the same speed here (docs/bench-throughput.md).
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        opts.log_severity_level = 3  # warnings about unused initialisers are noise here
        self._prefix = ort.InferenceSession(str(self.folder / PREFIX_FILE), opts,
                                            providers=["CPUExecutionProvider"])
        self._denoise = ort.InferenceSession(str(self.folder / DENOISE_FILE), opts,
                                             providers=["CPUExecutionProvider"])
        self._prefix_inputs = [i.name for i in self._prefix.get_inputs()]
        self._kv_names = [o.name for o in self._prefix.get_outputs()]

    @classmethod
    def open(cls, folder: str | Path) -> OnnxSampler | None:
        """The sampler of a checkpoint folder, or None (with a warning when files exist but do
        not match the weights) — the caller then loads the torch policy."""
        folder = Path(folder)
        paths = [folder / PREFIX_FILE, folder / DENOISE_FILE]
        if not any(p.is_file() for p in paths):
            return None
        digest = weights_digest(folder)
        try:
            sampler = cls(folder)
            recorded = [sess.get_modelmeta().custom_metadata_map.get(_DIGEST_KEY)
                        for sess in (sampler._prefix, sampler._denoise)]
        except Exception as err:  # ORT's load errors (Fail, InvalidProtobuf, ...) derive from Exception only
            warnings.warn(f"{folder}: the ONNX graphs cannot be loaded ({str(err).splitlines()[0]}); "
                          f"sampling through the torch modules — re-export with "
                          f"`reconvla-ur5 export-policy {folder}`", RuntimeWarning, stacklevel=2)
            return None
        if recorded != [digest, digest]:  # the weights or sizes changed since the export
            warnings.warn(f"{folder}: the ONNX graphs were exported from other weights or sizes than "
                          f"model.safetensors / config.json; sampling through the torch modules — "
                          f"re-export with `reconvla-ur5 export-policy {folder}`",
                          RuntimeWarning, stacklevel=2)
            return None
        return sampler

    def run(self, images: tuple[np.ndarray, ...], words: np.ndarray, state_norm: np.ndarray,
            noise: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        import time

        t0 = time.perf_counter()
        feeds = dict(zip(self._prefix_inputs, (*images, words, state_norm), strict=True))
        prefix = self._prefix.run(self._kv_names, feeds)
        t1 = time.perf_counter()
        feeds = {"noise": noise, **dict(zip(self._kv_names, prefix, strict=True))}
        actions, latents, velocity = self._denoise.run(["actions_norm", "latents", "velocity"], feeds)
        return t1 - t0, actions, latents, velocity


class OnnxCompactPolicy:
    """The compact policy of a checkpoint with exported graphs, sampled by ONNX Runtime;
    satisfies ``policy.protocol.Policy`` like ``CompactFlowPolicy`` (same inputs, outputs and
    noise use), without torch.

    ``open(folder)`` → the policy, or None when the folder has no graphs for its weights (with a
    warning when it has stale or broken ones): the caller then loads ``CompactFlowPolicy``.
    """

    def __init__(self, folder: Path, config, sampler: OnnxSampler, normalizer: dict[str, np.ndarray]):
        self.folder, self.config, self.sampler = folder, config, sampler
        self.chunk_size, self.cameras = config.chunk_size, tuple(config.cameras)
        self.latent_dim = config.width
        self.normalizer = normalizer  # state_mean, state_std, action_mean, action_std (float32)
        self._word_cache: dict[str, np.ndarray] = {}

    @classmethod
    def open(cls, folder: str | Path) -> OnnxCompactPolicy | None:
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        from reconvla_ur5.policy.compact_config import WEIGHTS_FILE, read_config

        folder = Path(folder)
        config = read_config(folder)
        sampler = OnnxSampler.open(folder)
        if sampler is None:
            return None
        try:  # the file the graphs' digest covers: only its statistics are read here
            tensors = load_file(str(folder / WEIGHTS_FILE))
        except (SafetensorError, OSError) as err:
            raise ValueError(f"{folder / WEIGHTS_FILE}: not a readable safetensors file ({err})") from None
        norm = {k: tensors[f"normalizer.{k}"].astype(np.float32)
                for k in ("state_mean", "state_std", "action_mean", "action_std")}
        return cls(folder, config, sampler, norm)

    # Policy protocol ------------------------------------------------------

    def sample(self, observation, k: int, generator):
        """Draw ``k`` chunks in one call; the noise ``(k, H, 7)`` comes from ``generator`` (a
        ``policy.noise.SeededNoise`` or a ``torch.Generator``)."""
        from reconvla_ur5.policy.noise import normal

        if not isinstance(k, int) or k < 1:
            raise ValueError(f"sample: k must be a positive integer, got {k!r}")
        return self.sample_from_noise(observation, normal(generator, (k, self.config.chunk_size,
                                                                      self.config.action_dim)))

    def reset(self) -> None:
        """No per-episode state."""

    def warm_up(self, k: int) -> None:
        """One sample of a blank observation: ORT's first run allocates its buffers."""
        from reconvla_ur5.policy.noise import SeededNoise
        from reconvla_ur5.policy.protocol import Observation

        c = self.config
        blank = Observation({cam: np.zeros((c.image_size, c.image_size, 3), np.uint8) for cam in c.cameras},
                            np.array([0.0] * (c.state_dim - 2) + [1.0, 0.0]), "", 0.0)
        self.sample(blank, k, SeededNoise(0))

    # ---------------------------------------------------------------------

    def sample_from_noise(self, observation, noise: np.ndarray):
        """Candidates for given noise ``(K, H, 7)`` (normalised units)."""
        import time

        from reconvla_ur5.conventions import GRIP_INDEX
        from reconvla_ur5.policy.compact_config import (
            check_noise_shape,
            observation_arrays,
            tokenize_instruction,
        )
        from reconvla_ur5.policy.protocol import Candidates

        c = self.config
        noise = np.asarray(noise)
        check_noise_shape(c, noise.shape)
        t0 = time.perf_counter()
        frames, state = observation_arrays(c, observation)
        images = [np.ascontiguousarray(frames[cam].transpose(2, 0, 1)[None]) for cam in c.cameras]
        n = self.normalizer
        state_norm = ((state.astype(np.float32)[None] - n["state_mean"]) / n["state_std"]).astype(np.float32)
        words = self._word_cache.get(observation.instruction)
        if words is None:
            words = self._word_cache[observation.instruction] = tokenize_instruction(
                observation.instruction, c.vocab_buckets, c.max_words)[None]
        t_in = time.perf_counter()
        prefix_s, actions, latents, _ = self.sampler.run(
            tuple(images), words, state_norm, np.ascontiguousarray(noise, dtype=np.float32))
        t1 = t_in + prefix_s
        a = actions * n["action_std"] + n["action_mean"]
        grip = a[..., GRIP_INDEX]
        a[..., GRIP_INDEX] = (np.clip(grip, 0.0, 1.0) if c.grip_threshold is None
                              else (grip > c.grip_threshold).astype(a.dtype))
        t2 = time.perf_counter()
        return Candidates(actions=a.astype(np.float32), latents=latents.astype(np.float32),
                          timings_s={"prefix": t1 - t0, "denoise": t2 - t1, "total": t2 - t0})
