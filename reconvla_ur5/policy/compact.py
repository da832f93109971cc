"""The compact flow-matching sim policy: a small π0-style policy of the project's own.

Shape (π0 in miniature):

- **Prefix** (computed once per observation): a shared CNN turns each camera's frame
  (resized to ``image_size`` with area averaging) into a grid of tokens, plus a learned
  camera embedding; the instruction becomes hashed word tokens (no hub tokenizer); the
  normalised 8-D state becomes one token. Each expert layer's cross-attention keys and
  values over these tokens are computed once and cached.
- **Action expert**: ``chunk_size`` action tokens, each ``action_in_proj(x_t)`` fused with a
  sinusoidal embedding of the flow time ``t`` (π0's ``action_time_mlp``), run through
  pre-norm layers of self-attention (among action tokens), cross-attention (to the cached
  prefix) and an MLP; a final LayerNorm gives ``z_a`` and ``action_out_proj`` the velocity.
- **Sampling**: π0's Euler scheme, ``num_steps`` steps with ``dt = -1/N`` from ``t = 1``
  (Gaussian noise) to ``t = 0``; ``x_{t+dt} = x_t + dt·v_t``. ``z_a`` is the input of
  ``action_out_proj`` at the last step. K candidates share one prefix; only the denoising
  is batched over K, with the noise drawn from the caller's generator (``policy.noise``).
- **Training target** (π0): ``x_t = t·ε + (1−t)·a``, ``u_t = ε − a``, MSE on ``v_t − u_t``.

Sampling runs this maths through a loaded checkpoint's exported ONNX graphs in ONNX Runtime
(``policy.compact_onnx``) or, without them, through traced, frozen graphs of the same operations
(see "Inference without per-operation overhead" below; ``fast=False`` or
``RECONVLA_COMPACT_FAST=0``: the eager modules).

States and actions are normalised with mean/std stored in the checkpoint; ``sample`` returns
unnormalised actions in the project's convention (``reconvla_ur5.conventions``), the grip snapped to open (0) / closed (1)
as the demonstrations command it (``grip_threshold``).
"""

from __future__ import annotations

import copy
import json
import math
import os
import threading
import time
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from reconvla_ur5.conventions import GRIP_INDEX
from reconvla_ur5.policy.compact_config import (  # noqa: F401  (re-exported: the checkpoint's names)
    CHECKPOINT_FORMAT,
    CONFIG_FILE,
    FAST_ENV,
    WEIGHTS_FILE,
    CompactFlowConfig,
    check_noise_shape,
    fast_default,
    observation_arrays,
    read_config,
    resize_frame,
    tokenize_instruction,
)
from reconvla_ur5.policy.noise import torch_normal
from reconvla_ur5.policy.protocol import Candidates, Generator, Observation


@dataclass
class Normalizer:
    """Per-dimension mean/std of states and actions (stored with the weights)."""

    state_mean: torch.Tensor
    state_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor

    # Dimensions that never vary (e.g. a fixed tool orientation) would divide by ~0.
    STD_FLOOR = 1e-3

    @classmethod
    def fit(cls, states: np.ndarray, actions: np.ndarray) -> Normalizer:
        def stats(x):
            x = torch.as_tensor(np.asarray(x, dtype=np.float64))
            return (x.mean(0).float(), x.std(0, unbiased=True).clamp_min(cls.STD_FLOOR).float())
        sm, ss = stats(states)
        am, as_ = stats(actions)
        return cls(sm, ss, am, as_)

    @classmethod
    def identity(cls, config: CompactFlowConfig) -> Normalizer:
        return cls(torch.zeros(config.state_dim), torch.ones(config.state_dim),
                   torch.zeros(config.action_dim), torch.ones(config.action_dim))

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f"normalizer.{k}": v.contiguous() for k, v in asdict(self).items()}

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> Normalizer:
        return cls(**{f.name: tensors[f"normalizer.{f.name}"] for f in fields(cls)})


# ── The network ──────────────────────────────────────────────────────────


def time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3,
                   max_period: float = 4.0) -> torch.Tensor:
    """π0's sine-cosine embedding of the flow time ``t`` (shape ``(B,)``) → ``(B, dim)``."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float32, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = t[:, None].float() * (2 * math.pi / period)[None, :]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def _normal_parameter(*shape: int, std: float = 0.02, zero_row: int | None = None) -> nn.Parameter:
    """N(0, std²) initial values (``zero_row`` set to 0): value for value what ``torch.randn``
    times ``std`` and torch's own initialisers draw. A shape-only build (the meta device:
    from_checkpoint's size check) draws nothing: random and arithmetic functions on meta tensors
    run as Python decompositions that import sympy and torch._dynamo, ~2.5 s of every run's start-up."""
    x = torch.empty(*shape)
    if not x.is_meta:
        x.normal_(0.0, std)
        if zero_row is not None:
            x[zero_row] = 0.0
    return nn.Parameter(x)


class ImageEncoder(nn.Module):
    """A small CNN shared by the cameras: ``(B, 3, S, S)`` uint8 → ``(B, tokens, width)``."""

    def __init__(self, config: CompactFlowConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c_out in config.conv_channels:
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1),
                       nn.GroupNorm(min(8, c_out), c_out), nn.GELU()]
            c_in = c_out
        self.conv = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, config.width)
        self.pos = _normal_parameter(config.tokens_per_camera, config.width)

    def forward(self, images_u8: torch.Tensor) -> torch.Tensor:
        x = images_u8.float() * (2.0 / 255.0) - 1.0
        x = self.conv(x)  # (B, C, s, s)
        return self.proj(x.flatten(2).transpose(1, 2)) + self.pos


class Attention(nn.Module):
    """Multi-head attention; ``kv`` may come precomputed (the cached prefix)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def split_kv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, _ = x.shape
        k, v = self.kv(x).view(b, n, 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        return k, v  # each (B, heads, N, head_dim)

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor],
                mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, w = x.shape
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, w))


class ExpertLayer(nn.Module):
    """Pre-norm: self-attention over action tokens, cross-attention to the prefix, MLP."""

    def __init__(self, config: CompactFlowConfig):
        super().__init__()
        w = config.width
        self.norm_self = nn.LayerNorm(w)
        self.self_attn = Attention(w, config.heads)
        self.norm_cross = nn.LayerNorm(w)
        self.cross_attn = Attention(w, config.heads)
        self.norm_mlp = nn.LayerNorm(w)
        self.mlp = nn.Sequential(nn.Linear(w, config.mlp_ratio * w), nn.GELU(),
                                 nn.Linear(config.mlp_ratio * w, w))

    def forward(self, x, prefix_kv, prefix_mask):
        h = self.norm_self(x)
        x = x + self.self_attn(h, self.self_attn.split_kv(h))
        x = x + self.cross_attn(self.norm_cross(x), prefix_kv, prefix_mask)
        return x + self.mlp(self.norm_mlp(x))


@dataclass
class Prefix:
    """The observation's encoding, reused by every denoising step and every candidate.

    ``kv[i]`` holds layer i's cross-attention keys/values ``(B, heads, P, head_dim)``;
    ``mask`` is ``(B, 1, 1, P)`` boolean, True where a prefix token may be attended.
    """

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    mask: torch.Tensor

    def expand(self, k: int) -> Prefix:
        """Share a batch-1 prefix across ``k`` candidates (views, no copies)."""
        if self.mask.shape[0] != 1:
            raise ValueError(f"Prefix.expand needs a batch-1 prefix, got batch {self.mask.shape[0]}")
        return Prefix([(a.expand(k, -1, -1, -1), b.expand(k, -1, -1, -1)) for a, b in self.kv],
                      self.mask.expand(k, -1, -1, -1))

    def repeat_interleave(self, n: int) -> Prefix:
        """Each observation's prefix ``n`` times in a row (several flow samples per frame)."""
        return Prefix([(a.repeat_interleave(n, 0), b.repeat_interleave(n, 0)) for a, b in self.kv],
                      self.mask.repeat_interleave(n, 0))


@dataclass
class DenoiseResult:
    """Normalised actions ``(B, H, A)``, ``z_a`` ``(B, H, width)`` and the last velocity."""

    actions: torch.Tensor
    latents: torch.Tensor
    last_velocity: torch.Tensor


class CompactFlowModel(nn.Module):
    """Prefix encoder + action expert; works on normalised states/actions."""

    def __init__(self, config: CompactFlowConfig):
        super().__init__()
        self.config = config
        w = config.width
        self.image_encoder = ImageEncoder(config)
        self.camera_embedding = _normal_parameter(len(config.cameras), w)
        self.word_embedding = nn.Embedding(config.vocab_buckets, w, padding_idx=0,  # its own init, without meta arithmetic
                                           _weight=_normal_parameter(config.vocab_buckets, w, std=1.0, zero_row=0))
        self.word_pos = _normal_parameter(config.max_words, w)
        self.state_proj = nn.Sequential(nn.Linear(config.state_dim, w), nn.GELU(), nn.Linear(w, w))
        self.prefix_norm = nn.LayerNorm(w)
        self.action_in_proj = nn.Linear(config.action_dim, w)
        self.action_time_mlp_in = nn.Linear(2 * w, w)
        self.action_time_mlp_out = nn.Linear(w, w)
        self.action_pos = _normal_parameter(config.chunk_size, w)
        self.layers = nn.ModuleList(ExpertLayer(config) for _ in range(config.expert_layers))
        self.final_norm = nn.LayerNorm(w)
        self.action_out_proj = nn.Linear(w, config.action_dim)

    def encode_prefix(self, images: dict[str, torch.Tensor], words: torch.Tensor,
                      state_norm: torch.Tensor) -> Prefix:
        """``images[cam]`` ``(B, 3, S, S)`` uint8, ``words`` ``(B, max_words)``, state ``(B, 8)``."""
        b = state_norm.shape[0]
        cams = torch.stack([images[c] for c in self.config.cameras], 1)  # (B, C, 3, S, S)
        img_tok = self.image_encoder(cams.flatten(0, 1))  # (B·C, T, w)
        img_tok = img_tok.view(b, len(self.config.cameras), -1, self.config.width)
        img_tok = (img_tok + self.camera_embedding[None, :, None, :]).flatten(1, 2)
        word_tok = self.word_embedding(words) + self.word_pos
        state_tok = self.state_proj(state_norm)[:, None, :]
        tokens = self.prefix_norm(torch.cat([img_tok, word_tok, state_tok], 1))
        keep = torch.cat([torch.ones(b, img_tok.shape[1], dtype=torch.bool, device=words.device),
                          words != 0,
                          torch.ones(b, 1, dtype=torch.bool, device=words.device)], 1)
        return Prefix([layer.cross_attn.split_kv(tokens) for layer in self.layers],
                      keep[:, None, None, :])

    def expert(self, prefix: Prefix, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Final hidden states (the input of ``action_out_proj``) ``(B, H, width)``."""
        temb = time_embedding(t, self.config.width)[:, None, :].expand(-1, x_t.shape[1], -1)
        h = torch.cat([self.action_in_proj(x_t), temb], -1)
        h = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(h))) + self.action_pos
        for layer, kv in zip(self.layers, prefix.kv, strict=True):
            h = layer(h, kv, prefix.mask)
        return self.final_norm(h)

    def velocity(self, prefix: Prefix, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.action_out_proj(self.expert(prefix, x_t, t))

    def flow_loss(self, prefix: Prefix, actions: torch.Tensor, noise: torch.Tensor,
                  t: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        """π0's flow-matching loss; ``pad`` ``(B, H)`` True marks steps past the episode end."""
        tt = t[:, None, None]
        x_t = tt * noise + (1 - tt) * actions
        err = (self.velocity(prefix, x_t, t) - (noise - actions)).pow(2).mean(-1)
        if pad is None:
            return err.mean()
        keep = (~pad).float()
        return (err * keep).sum() / keep.sum().clamp_min(1.0)

    @torch.no_grad()
    def denoise(self, prefix: Prefix, noise: torch.Tensor) -> DenoiseResult:
        """Euler-integrate from ``noise`` at t = 1 to t = 0 in ``num_steps`` steps."""
        n = self.config.num_steps
        dt = -1.0 / n
        x = noise
        for step in range(n):
            t = torch.full((x.shape[0],), 1.0 + step * dt, dtype=x.dtype, device=x.device)
            z = self.expert(prefix, x, t)
            v = self.action_out_proj(z)
            x = x + dt * v
        return DenoiseResult(x, z, v)


# ── Inference without per-operation overhead ─────────────────────────────
#
# At ~1 M parameters, eager PyTorch spends about half of a K = 1 call dispatching the ~100
# small operations of each Euler step rather than computing. For sampling only, the policy
# runs two traced, frozen TorchScript graphs made from copies of the current weights: the
# prefix encoder (``encode_prefix`` traced as it is) and the whole Euler loop for one K,
# unrolled (``_EulerLoop``). The loop does the expert's operations on the same operands, so
# it gives the eager results bit for bit on this machine's kernels (the tests allow 1e-5);
# what it saves besides the per-operation dispatch:
#
# - the schedule's ten time embeddings, computed once per graph instead of every step;
# - the K-fold expanded prefix: all K·H action tokens attend to the batch-1 prefix in one
#   attention, its padding mask turned into the additive form once per observation (the
#   eager attention converts the boolean mask in each of its 30 calls);
# - Python: each graph runs in TorchScript's interpreter, one call per sample.
#
# The same two modules, exported to ONNX (``policy.compact_onnx``), are what a loaded
# checkpoint with an export samples through: ONNX Runtime's kernels take ~0.85× the traced
# graphs' time, within 1e-5 of them. The traced graphs serve everything else: a checkpoint
# without an export, weights changed since loading (training), copies.
#
# Training (``flow_loss``, gradients) and ``CompactFlowModel.denoise`` stay eager: they are
# the reference. The graphs are dropped and rebuilt when a weight changes (in-place updates,
# ``load_state_dict`` included, bump a tensor's version) and are not used while a forward
# hook is registered on the model, since a graph would not call it.
# ``RECONVLA_COMPACT_FAST=0`` or ``CompactFlowPolicy(..., fast=False)`` turns them off;
# ``RECONVLA_COMPACT_FAST=onnx`` keeps a checkpoint's exported ONNX graphs but never traces
# (``traced = False``: without an export, the eager modules).

_MAX_DENOISE_GRAPHS = 8  # one per K; a caller uses a handful (1, 10, 40)


class GraphBuildError(RuntimeError):
    """Tracing or freezing an inference graph failed; the policy then samples eagerly."""


class _PrefixGraph(nn.Module):
    """``encode_prefix`` of one observation as a tuple ``(k0, v0, k1, v1, ..., mask)``; the
    mask additive, 0 where a token may be attended and -inf on padding words (what the
    attention makes of the boolean mask on every eager call)."""

    def __init__(self, model: CompactFlowModel):
        super().__init__()
        self.model = _copy(model)

    def forward(self, images: tuple[torch.Tensor, ...], words: torch.Tensor,
                state_norm: torch.Tensor) -> tuple[torch.Tensor, ...]:
        cams = dict(zip(self.model.config.cameras, images, strict=True))
        prefix = self.model.encode_prefix(cams, words, state_norm)
        mask = torch.zeros(prefix.mask.shape, dtype=torch.float32).masked_fill(~prefix.mask,
                                                                               float("-inf"))
        return (*(t for kv in prefix.kv for t in kv), mask)


class _EulerLoop(nn.Module):
    """``CompactFlowModel.denoise`` for K noises sharing one batch-1 prefix, unrolled.

    Made from a copy of the model's modules, doing each step's operations as ``expert`` does
    them (the same products on the same operands, so the same float32 results), on the
    ``(K·H, width)`` rows of all candidates; only the schedule's time embeddings are computed
    here, once. ``forward(noise, prefix)`` takes the noise ``(K, H, A)`` and the batch-1 prefix
    as ``_PrefixGraph`` gives it, and returns the actions, ``z_a`` and the last velocity as
    ``denoise`` does. K is read from the noise, so one export serves every K
    (``policy.compact_onnx``); a trace is still made per K.
    """

    def __init__(self, model: CompactFlowModel):
        super().__init__()
        cfg = model.config
        self.chunk, self.width, self.heads = cfg.chunk_size, cfg.width, cfg.heads
        self.steps, self.dt = cfg.num_steps, -1.0 / cfg.num_steps
        for name in ("action_in_proj", "action_time_mlp_in", "action_time_mlp_out", "layers",
                     "final_norm", "action_out_proj"):
            setattr(self, name, _copy(getattr(model, name)))
        with torch.no_grad():
            # t = 1, 1 - 1/N, ..., as denoise makes them (float32), embedded once.
            t = torch.tensor([1.0 + step * self.dt for step in range(self.steps)])
            self.register_buffer("time_emb", time_embedding(t, cfg.width))  # (N, width)
            self.register_buffer("action_pos", model.action_pos.detach().clone())  # (H, width)

    def forward(self, noise: torch.Tensor, prefix: tuple[torch.Tensor, ...]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h, w, heads = self.chunk, self.width, self.heads
        hd, a_dim = w // heads, noise.shape[-1]
        # SDPA's own default, 1/sqrt(head_dim), as a constant: an export then folds it instead of
        # computing it from the tensors' shapes in every attention.
        scale = 1.0 / math.sqrt(hd)
        kv, mask = prefix[:-1], prefix[-1]
        x = z = v = noise
        for step in range(self.steps):
            a = self.action_in_proj(x.reshape(-1, a_dim))  # (K·H, width)
            hid = torch.cat([a, self.time_emb[step:step + 1].expand(a.shape[0], -1)], -1)
            hid = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(hid)))
            hid = (hid.view(-1, h, w) + self.action_pos).view(-1, w)
            for i, layer in enumerate(self.layers):
                y = layer.norm_self(hid)
                q = layer.self_attn.q(y).view(-1, h, heads, hd).transpose(1, 2)
                key, val = layer.self_attn.kv(y).view(-1, h, 2, heads, hd).permute(2, 0, 3, 1, 4)
                y = F.scaled_dot_product_attention(q, key, val, scale=scale).transpose(1, 2).reshape(-1, w)
                hid = hid + layer.self_attn.out(y)
                # All K·H action tokens attend to the one shared prefix: a batch-1 attention.
                q = layer.cross_attn.q(layer.norm_cross(hid)).view(1, -1, heads, hd).transpose(1, 2)
                y = F.scaled_dot_product_attention(q, kv[2 * i], kv[2 * i + 1], attn_mask=mask, scale=scale)
                hid = hid + layer.cross_attn.out(y.transpose(1, 2).reshape(-1, w))
                hid = hid + layer.mlp(layer.norm_mlp(hid))
            z = self.final_norm(hid)
            v = self.action_out_proj(z).view(-1, h, a_dim)
            x = x + self.dt * v
        return x, z.view(-1, h, w), v


def _copy(module: nn.Module) -> nn.Module:
    """A detached copy of a module, so that a graph owns its weights."""
    return copy.deepcopy(module).requires_grad_(False)


class InferenceGraphs:
    """The traced prefix and Euler-loop graphs of one model: built lazily (the prefix graph on
    the first sample, one loop graph per K), dropped when the weights change.

    ``prepare(model)`` says whether the graphs may serve ``model`` now — False while a forward
    hook is registered, or for weights off the CPU or not float32 — and drops stale graphs.
    Copying or pickling a policy copies no graphs (they are rebuilt on first use).
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._key: list | None = None
        self._usable = False  # the weights are float32 on the CPU
        self._prefix: tuple | None = None  # (input shapes, graph)
        self._denoise: dict[int, torch.jit.ScriptModule] = {}
        self.builds = 0  # graphs traced so far (tests and benchmarks read it)
        self.failed = ""  # why tracing failed once (then sampling stays eager)

    def __reduce__(self):
        return (InferenceGraphs, ())

    @staticmethod
    def _state_key(model: CompactFlowModel) -> list | None:
        """Identity, storage and version of every weight (None while a forward hook is set).

        A plain walk of the module tree (``model.modules()`` costs more than this whole key).
        """
        if nn.modules.module._global_forward_hooks or nn.modules.module._global_forward_pre_hooks:
            return None
        tensors: list = []
        stack: list = [model]
        while stack:
            module = stack.pop()
            if module is None:  # a submodule slot set to None
                continue
            if module._forward_hooks or module._forward_pre_hooks:
                return None
            tensors.extend(module._parameters.values())
            if module._buffers:
                tensors.extend(module._buffers.values())
            stack.extend(module._modules.values())
        tensors = [t for t in tensors if t is not None]
        return [id(model), model.config, *map(id, tensors), *[t.data_ptr() for t in tensors],
                *[t._version for t in tensors]]

    def prepare(self, model: CompactFlowModel) -> bool:
        key = self._state_key(model)
        if key is None or self.failed:
            return False
        if key != self._key:
            usable = all(t.device.type == "cpu" and t.dtype == torch.float32
                         for t in (*model.parameters(), *model.buffers()))
            with self._lock:
                self._key, self._usable, self._prefix, self._denoise = key, usable, None, {}
        return self._usable

    def encode_prefix(self, model: CompactFlowModel, images: tuple[torch.Tensor, ...],
                      words: torch.Tensor, state_norm: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """A batch-1 observation's prefix as ``_PrefixGraph`` gives it (under inference mode)."""
        shapes = (tuple(t.shape for t in images), words.shape, state_norm.shape)
        with self._lock:
            if self._prefix is None or self._prefix[0] != shapes:
                graph = self._build(lambda: _PrefixGraph(model), (images, words, state_norm))
                self._prefix = (shapes, graph)
            graph = self._prefix[1]
        return _run(graph, images, words, state_norm)

    def denoise(self, model: CompactFlowModel, prefix: tuple[torch.Tensor, ...],
                noise: torch.Tensor) -> DenoiseResult:
        """``model.denoise`` for K noises sharing one prefix, as ``encode_prefix`` gives it."""
        k = noise.shape[0]
        with self._lock:
            graph = self._denoise.get(k)
            if graph is None:
                if len(self._denoise) >= _MAX_DENOISE_GRAPHS:
                    self._denoise.pop(next(iter(self._denoise)))  # the oldest K
                graph = self._build(lambda: _EulerLoop(model), (noise, prefix))
                self._denoise[k] = graph
        return DenoiseResult(*_run(graph, noise, prefix))

    def _build(self, make, example: tuple) -> torch.jit.ScriptModule:
        if self.failed:
            raise GraphBuildError(self.failed)
        # Made outside inference mode, so that the copied weights are ordinary tensors.
        # torch 2.11 marks torch.jit deprecated in favour of torch.compile; on this model, one
        # CPU thread, torch.compile took ~2 min to compile in a side test and then ran no faster
        # than the frozen trace (docs/bench-throughput.md). The warnings are expected here.
        try:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                graph = torch.jit.freeze(torch.jit.trace(make().eval(), example, check_trace=False))
        except Exception as err:
            self.failed = f"{type(err).__name__}: {err}"
            raise GraphBuildError(self.failed) from err
        self.builds += 1
        return graph


def _run(graph: torch.jit.ScriptModule, *args):
    # The profiling executor's passes add nothing on a CPU without a fuser and cost two slow
    # first runs; with them off the frozen graph runs as traced.
    with torch.jit.optimized_execution(False):
        return graph(*args)


# ── The policy ───────────────────────────────────────────────────────────


class CompactFlowPolicy:
    """The embedded default policy of the sim cell; satisfies ``policy.protocol.Policy``.

    ``CompactFlowPolicy(config)`` builds random weights (identity normalisation);
    ``CompactFlowPolicy.from_checkpoint(folder)`` loads ``config.json`` + ``model.safetensors``.
    ``fast``: sample through traced graphs of the same operations (see "Inference without
    per-operation overhead" above); None means on unless ``RECONVLA_COMPACT_FAST`` is 0 or
    ``onnx``. The attribute may be switched at any time. A checkpoint with exported ONNX graphs
    is served by ``policy.compact_onnx.OnnxCompactPolicy`` instead (``policy.checkpoint.load_compact``).
    """

    def __init__(self, config: CompactFlowConfig | None = None,
                 normalizer: Normalizer | None = None, num_threads: int | None = 1,
                 fast: bool | None = None):
        self.config = config or CompactFlowConfig()
        default_fast, self.traced = fast_default()
        self.fast = default_fast if fast is None else bool(fast)
        self.graphs = InferenceGraphs()
        # Torch threads while sampling (restored after): this model is too small to gain from
        # more, and 2 threads on a loaded 2-core host made K=10 sampling ~12x slower
        # (1.18 s vs 0.09 s). None leaves the process's setting alone.
        self.num_threads = num_threads
        self.model = CompactFlowModel(self.config).eval()
        self.normalizer = normalizer or Normalizer.identity(self.config)
        self.chunk_size, self.cameras = self.config.chunk_size, tuple(self.config.cameras)
        self.latent_dim = self.config.width
        self._word_cache: dict[str, torch.Tensor] = {}

    # Policy protocol ------------------------------------------------------

    def sample(self, observation: Observation, k: int, generator: Generator) -> Candidates:
        """Draw ``k`` chunks in one call; the noise ``(k, H, 7)`` comes from ``generator``."""
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"sample: k must be a positive integer, got {k!r}")
        shape = (k, self.config.chunk_size, self.config.action_dim)
        return self.sample_from_noise(observation, torch_normal(generator, shape))

    def reset(self) -> None:
        """The compact policy keeps no per-episode state."""

    def warm_up(self, k: int) -> None:
        """Build the inference graphs for ``k`` candidates now (one sample of a blank
        observation), so the first real decision does not pay the 0.3–1.3 s of tracing — longer
        than a UR5 cell's decision watchdog."""
        c = self.config
        blank = Observation({cam: np.zeros((c.image_size, c.image_size, 3), np.uint8) for cam in c.cameras},
                            np.array([0.0] * (c.state_dim - 2) + [1.0, 0.0]), "", 0.0)
        self.sample(blank, k, torch.Generator().manual_seed(0))

    # ---------------------------------------------------------------------

    def sample_from_noise(self, observation: Observation, noise: torch.Tensor) -> Candidates:
        """Candidates for given noise ``(K, H, 7)`` (normalised units): one prefix, K chunks."""
        check_noise_shape(self.config, tuple(noise.shape))
        previous_threads = torch.get_num_threads()
        if self.num_threads is not None and self.num_threads != previous_threads:
            torch.set_num_threads(self.num_threads)
        try:
            t0 = time.perf_counter()
            inputs = self.observation_tensors(observation)
            noise = noise.float()
            result = None
            if self.fast and self.traced and noise.device.type == "cpu" and self.graphs.prepare(self.model):
                try:
                    images, words, state = inputs
                    with torch.inference_mode():
                        prefix = self.graphs.encode_prefix(
                            self.model, tuple(images[c] for c in self.config.cameras), words, state)
                        t1 = time.perf_counter()
                        result = self.graphs.denoise(self.model, prefix, noise)
                        actions = self.unnormalize_actions(result.actions)
                except GraphBuildError as err:  # e.g. a torch without TorchScript tracing
                    warnings.warn(f"compact policy: sampling eagerly, the traced graphs failed: "
                                  f"{err}", RuntimeWarning, stacklevel=2)
                    result = None
            if result is None:
                with torch.no_grad():
                    prefix = self.model.encode_prefix(*inputs)
                t1 = time.perf_counter()
                result = self.model.denoise(prefix.expand(noise.shape[0]), noise)
                actions = self.unnormalize_actions(result.actions)
            t2 = time.perf_counter()
        finally:
            if torch.get_num_threads() != previous_threads:
                torch.set_num_threads(previous_threads)
        return Candidates(actions=actions.numpy().astype(np.float32),
                          latents=result.latents.numpy().astype(np.float32),
                          timings_s={"prefix": t1 - t0, "denoise": t2 - t1, "total": t2 - t0})

    def observation_tensors(self, observation: Observation):
        """Validate one observation and turn it into batch-1 model inputs."""
        frames, state = observation_arrays(self.config, observation)
        images = {cam: torch.from_numpy(small).permute(2, 0, 1)[None] for cam, small in frames.items()}
        state_t = torch.from_numpy(state).float()[None]
        state_norm = (state_t - self.normalizer.state_mean) / self.normalizer.state_std
        return images, self.words(observation.instruction), state_norm

    def words(self, instruction: str) -> torch.Tensor:
        """Hashed word ids ``(1, max_words)`` for an instruction (cached per text)."""
        if instruction not in self._word_cache:
            ids = tokenize_instruction(instruction, self.config.vocab_buckets, self.config.max_words)
            self._word_cache[instruction] = torch.from_numpy(ids)[None]
        return self._word_cache[instruction]

    def unnormalize_actions(self, actions_norm: torch.Tensor) -> torch.Tensor:
        """Normalised ``(..., 7)`` → the project's action convention; grip snapped to {0, 1} at
        ``grip_threshold`` (or clipped to [0, 1] when it is None)."""
        a = actions_norm * self.normalizer.action_std + self.normalizer.action_mean
        grip = a[..., GRIP_INDEX]
        if self.config.grip_threshold is None:
            a[..., GRIP_INDEX] = grip.clamp(0.0, 1.0)
        else:
            a[..., GRIP_INDEX] = (grip > self.config.grip_threshold).to(a.dtype)
        return a

    # Checkpoints --------------------------------------------------------

    def save(self, folder: str | Path, extra: dict | None = None) -> None:
        """Write ``config.json`` and ``model.safetensors`` (each to a temp name, then renamed),
        removing the ONNX graphs of earlier weights in ``folder``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().contiguous() for k, v in self.model.state_dict().items()}
        tensors.update(self.normalizer.tensors())
        tmp_weights = folder / (WEIGHTS_FILE + ".tmp")
        save_file(tensors, str(tmp_weights), metadata={"format": CHECKPOINT_FORMAT})
        os.chmod(tmp_weights, 0o644)  # safetensors writes 0600; a shipped artifact is readable
        config = {"format": CHECKPOINT_FORMAT, "model": self.config.to_json(), **(extra or {})}
        tmp_config = folder / (CONFIG_FILE + ".tmp")
        tmp_config.write_text(json.dumps(config, indent=2) + "\n")
        from reconvla_ur5.policy.compact_onnx import EXPORT_FILES

        for name in EXPORT_FILES:  # graphs of the weights being replaced (re-export: compact_onnx.export)
            (folder / name).unlink(missing_ok=True)
        os.replace(tmp_weights, folder / WEIGHTS_FILE)
        os.replace(tmp_config, folder / CONFIG_FILE)

    @classmethod
    def from_checkpoint(cls, folder: str | Path, num_threads: int | None = 1,
                        fast: bool | None = None) -> CompactFlowPolicy:
        """Load a checkpoint folder written by :meth:`save` (``reconvla-ur5 train-policy``)."""
        folder = Path(folder)
        config, cfg_path = read_config(folder), folder / CONFIG_FILE
        weights_path = folder / WEIGHTS_FILE
        try:
            tensors = load_file(str(weights_path))
        except (SafetensorError, OSError) as err:  # truncated, or not safetensors at all
            raise ValueError(f"{weights_path}: not a readable safetensors file ({err})") from None
        bad = sorted(k for k, v in tensors.items() if not torch.isfinite(v).all())
        if bad:
            raise ValueError(f"{weights_path}: tensor(s) {bad[:5]} hold NaN or infinite values")
        # The sizes in config.json are checked against the tensors before anything is allocated:
        # a corrupt size (vocab_buckets 1e9) would otherwise ask torch for hundreds of GB. Each
        # layer holds tensors, so more layers than tensors cannot match (and would take long to build).
        if max(config.expert_layers, len(config.conv_channels)) > len(tensors):
            raise ValueError(f"{weights_path}: does not match {cfg_path}: its {len(tensors)} tensors cannot hold "
                             f"{config.expert_layers} expert layers and {len(config.conv_channels)} conv layers")
        try:
            with torch.device("meta"):
                shapes = {k: tuple(v.shape) for k, v in CompactFlowModel(config).state_dict().items()}
        except (TypeError, RuntimeError, OverflowError) as err:  # a size torch cannot describe (2**63)
            raise ValueError(f"{cfg_path} 'model': sizes out of range: {str(err).splitlines()[0]}") from None
        shapes.update({k: tuple(v.shape) for k, v in Normalizer.identity(config).tensors().items()})
        missing, unexpected = sorted(set(shapes) - set(tensors)), sorted(set(tensors) - set(shapes))
        wrong = [f"{k} {tuple(tensors[k].shape)} (expected {shapes[k]})" for k in sorted(shapes)
                 if k in tensors and tuple(tensors[k].shape) != shapes[k]]
        if missing or unexpected or wrong:
            raise ValueError(f"{weights_path}: does not match {cfg_path} — missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}, wrong shape {wrong[:3]}")
        policy = cls(config, num_threads=num_threads, fast=fast)
        norm_keys = set(policy.normalizer.tensors())
        missing = sorted(norm_keys - set(tensors))
        if missing:
            raise ValueError(f"{weights_path}: missing tensors {missing}")
        policy.normalizer = Normalizer.from_tensors(tensors)
        if not all(bool((std > 0).all()) for std in (policy.normalizer.state_std, policy.normalizer.action_std)):
            raise ValueError(f"{weights_path}: normalizer.state_std / action_std must be positive")
        weights = {k: v for k, v in tensors.items() if k not in norm_keys}
        try:
            result = policy.model.load_state_dict(weights, strict=False)
        except RuntimeError as err:  # shape mismatch
            raise ValueError(f"{weights_path}: does not match {cfg_path}: "
                             f"{str(err).splitlines()[-1].strip()}") from None
        if result.missing_keys or result.unexpected_keys:
            raise ValueError(f"{weights_path}: does not match {cfg_path} — missing "
                             f"{result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]}")
        return policy


@dataclass
class ParameterCount:
    """Parameters per part, for reports."""

    total: int
    parts: dict[str, int] = field(default_factory=dict)


def count_parameters(model: CompactFlowModel) -> ParameterCount:
    parts: dict[str, int] = {}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        parts[top] = parts.get(top, 0) + p.numel()
    return ParameterCount(sum(parts.values()), parts)
