"""Training the compact flow-matching sim policy on demonstrations (``reconvla-ur5 train-policy``).

Reads a LeRobotDataset v3 folder into memory (``policy.dataset``), holds out a fraction of
the episodes (by episode), trains with π0's flow-matching loss on one CPU thread, and
writes to ``--out``: ``model.safetensors`` + ``config.json`` (loadable with
``CompactFlowPolicy.from_checkpoint``), ``loss.png``, ``train_log.json`` (per-step loss,
held-out loss) and ``eval.json`` (the spread of K candidates' errors on held-out frames).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from reconvla_ur5.files import atomic_folder, write_json_atomic
from reconvla_ur5.policy import compact_onnx
from reconvla_ur5.policy.compact import (
    CompactFlowConfig,
    CompactFlowPolicy,
    Normalizer,
    count_parameters,
)
from reconvla_ur5.policy.dataset import (
    DemoFrames,
    concat_demos,
    load_demos,
    recorded_seeds,
    split_episodes,
)
from reconvla_ur5.policy.protocol import Observation

EXECUTED_STEP = 0  # the chunk's first action is the one a receding-horizon loop executes


# The arguments a resumed run must share with the run it continues.
RUN_KEYS = ("dataset", "seed", "steps", "batch_size", "flow_samples", "lr", "warmup_steps", "holdout",
            "val_every", "threads", "shift_px", "image_size", "width", "expert_layers", "chunk_size", "ema",
            "checkpoint_every")
RESUME_DIR = "resume"


@dataclass(frozen=True)
class TrainSettings:
    """One training run (``reconvla-ur5 train-policy`` builds it from its flags; the defaults
    are the flags'). ``command`` is recorded in the checkpoint as the run's provenance."""

    dataset: tuple[Path, ...]
    out: Path
    command: str = ""
    ema: float = 0.999
    checkpoint_every: int = 0
    resume: bool = False
    seed: int = 0
    steps: int = 3000
    batch_size: int = 64
    flow_samples: int = 2
    lr: float = 5e-4
    warmup_steps: int = 200
    holdout: float = 0.1
    val_every: int = 250
    eval_frames: int = 300
    eval_k: int = 10
    threads: int = 1
    shift_px: int | None = None
    image_size: int = CompactFlowConfig.image_size
    width: int = CompactFlowConfig.width
    expert_layers: int = CompactFlowConfig.expert_layers
    chunk_size: int = CompactFlowConfig.chunk_size


def run_signature(settings: TrainSettings) -> dict:
    return {k: ([str(p) for p in settings.dataset] if k == "dataset" else getattr(settings, k)) for k in RUN_KEYS}


class EMA:
    """Exponential moving average of a model's floating-point weights (what is saved and
    evaluated). The decay warms up as ``min(decay, (1 + t) / (10 + t))``, so early averages
    are not dominated by the random initial weights."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                self.shadow[k].copy_(v)


def save_resume(folder: Path, step: int, model, ema: EMA | None, opt, gen: torch.Generator,
                rng: np.random.Generator, losses: list[float], val: list, train_s: float, signature: dict) -> None:
    """Everything a run needs to continue bit for bit: weights, EMA, AdamW moments, both
    generators, the logs; safetensors + JSON (no pickle), written to a temp folder and renamed."""
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    if ema is not None:
        tensors.update({f"ema.{k}": v.contiguous() for k, v in ema.shadow.items()})
    names = [n for n, _ in model.named_parameters()]
    params = [p for _, p in model.named_parameters()]
    for name, p in zip(names, params, strict=True):
        for key, value in opt.state.get(p, {}).items():
            tensors[f"opt.{name}.{key}"] = torch.as_tensor(value).detach().contiguous()
    tensors["generator"] = gen.get_state()
    with atomic_folder(folder) as tmp:
        save_file(tensors, str(tmp / "state.safetensors"))
        (tmp / "state.json").write_text(json.dumps({"step": step, "rng": rng.bit_generator.state, "losses": losses,
                                                    "val": val, "train_s": train_s, "run": signature}) + "\n")


def load_resume(folder: Path, model, ema: EMA | None, opt, gen: torch.Generator, rng: np.random.Generator,
                signature: dict) -> tuple[int, list[float], list, float]:
    """Restore :func:`save_resume`'s state; refuses a run with other arguments."""
    from safetensors.torch import load_file

    if not (folder / "state.json").is_file():
        raise FileNotFoundError(f"--resume: {folder} holds no resume state (state.json); "
                                f"was the run started with --checkpoint-every?")
    meta = json.loads((folder / "state.json").read_text())
    if meta["run"] != signature:
        diff = sorted(k for k in signature if meta["run"].get(k) != signature[k])
        raise ValueError(f"--resume: the run in {folder.parent} was started with other arguments ({', '.join(diff)}); "
                         f"resume it with the same ones")
    tensors = load_file(str(folder / "state.safetensors"))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    if ema is not None:
        ema.shadow = {k[4:]: v.clone() for k, v in tensors.items() if k.startswith("ema.")}
    for name, p in model.named_parameters():
        state = {key.split(".")[-1]: v for key, v in tensors.items()
                 if key.startswith(f"opt.{name}.") and key.count(".") == name.count(".") + 2}
        if state:
            opt.state[p] = state
    gen.set_state(tensors["generator"])
    rng.bit_generator.state = meta["rng"]
    return meta["step"], meta["losses"], [tuple(v) for v in meta["val"]], meta["train_s"]


def random_shift(images: torch.Tensor, max_px: int, gen: torch.Generator) -> torch.Tensor:
    """DrQ-style augmentation: shift each ``(B, 3, S, S)`` image by up to ``max_px`` pixels."""
    if max_px <= 0:
        return images
    b, _, s, _ = images.shape
    padded = torch.nn.functional.pad(images.float(), (max_px,) * 4, mode="replicate")
    offs = torch.randint(0, 2 * max_px + 1, (b, 2), generator=gen)
    out = torch.stack([padded[i, :, y:y + s, x:x + s] for i, (y, x) in enumerate(offs.tolist())])
    return out.to(images.dtype)


class Batcher:
    """Turns frame indices into normalised model inputs."""

    def __init__(self, frames: DemoFrames, policy: CompactFlowPolicy):
        self.frames = frames
        self.policy = policy
        norm = policy.normalizer
        self.state_n = (torch.from_numpy(frames.state) - norm.state_mean) / norm.state_std
        self.action_n = (torch.from_numpy(frames.action) - norm.action_mean) / norm.action_std
        self.task_words = torch.cat([policy.words(t) for t in frames.tasks]) if frames.tasks else None
        self.images = {c: torch.from_numpy(frames.images[c]).permute(0, 3, 1, 2)
                       for c in policy.config.cameras}

    def __call__(self, idx: np.ndarray, shift_px: int = 0, gen: torch.Generator | None = None):
        chunk, pad = self.frames.chunk_indices(idx, self.policy.config.chunk_size)
        idx_t = torch.from_numpy(idx)
        images = {c: v[idx_t] for c, v in self.images.items()}
        if shift_px:
            images = {c: random_shift(v, shift_px, gen) for c, v in images.items()}
        words = self.task_words[torch.from_numpy(self.frames.task_index[idx])]
        return ((images, words, self.state_n[idx_t]),
                self.action_n[torch.from_numpy(chunk)], torch.from_numpy(pad))


def sample_time(n: int, gen: torch.Generator) -> torch.Tensor:
    """π0's flow time: Beta(1.5, 1) scaled into [0.001, 1], favouring the noisy end."""
    # Beta(1.5, 1) by inverse CDF (F(t) = t^1.5), so the caller's generator drives it.
    u = torch.rand(n, generator=gen)
    return u.pow(1.0 / 1.5) * 0.999 + 0.001


def evaluate_candidates(policy: CompactFlowPolicy, frames: DemoFrames, idx: np.ndarray, k: int,
                        seed: int) -> dict:
    """Spread of the K candidates' errors ``||â[:6] − a_gt[:6]||`` against the expert's action.

    For each frame: the executed (first) action's error of every candidate, and the
    chunk-mean error over the steps inside the episode. Summaries over frames are medians
    (and means) of the per-frame min / median / max over K, the first candidate (the
    ``default`` selection), the element-wise mean of the K chunks (``mean`` selection) and
    the oracle best (what a perfect selector would reach).
    """
    gen = torch.Generator().manual_seed(seed)
    chunk, pad = frames.chunk_indices(idx, policy.config.chunk_size)
    first, chunk_err, mean_first = [], [], []
    for i, g in enumerate(idx):
        obs = Observation(images={c: frames.images[c][g] for c in policy.config.cameras},
                          state=frames.state[g], instruction=frames.tasks[frames.task_index[g]])
        cand = policy.sample(obs, k, gen).actions  # (K, H, 7)
        gt = frames.action[chunk[i]]  # (H, 7)
        err = np.linalg.norm(cand[:, :, :6] - gt[None, :, :6], axis=-1)  # (K, H)
        first.append(err[:, EXECUTED_STEP])
        chunk_err.append(err[:, ~pad[i]].mean(1))
        mean_first.append(np.linalg.norm(cand[:, EXECUTED_STEP, :6].mean(0) - gt[EXECUTED_STEP, :6]))
    first_a, chunk_a = np.stack(first), np.stack(chunk_err)

    def summary(e: np.ndarray) -> dict:
        lo, med, hi = e.min(1), np.median(e, 1), e.max(1)
        return {"per_frame_min": {"median": float(np.median(lo)), "mean": float(lo.mean())},
                "per_frame_median": {"median": float(np.median(med)), "mean": float(med.mean())},
                "per_frame_max": {"median": float(np.median(hi)), "mean": float(hi.mean())},
                "default_first_candidate_mean": float(e[:, 0].mean()),
                "oracle_best_mean": float(lo.mean()),
                "max_over_min_median": float(np.median(hi / np.maximum(lo, 1e-12)))}

    return {"frames": int(len(idx)), "k": int(k), "seed": int(seed),
            "error": "||a_hat[:6] - a_gt[:6]||_2 (metres and radians mixed, unnormalised)",
            "executed_action": {**summary(first_a),
                                "mean_of_k_chunks_mean": float(np.mean(mean_first))},
            "chunk_mean": summary(chunk_a)}


def plot_loss(path: Path, losses: list[float], val: list[tuple[int, float]]) -> None:
    """Training loss (raw and EMA) and held-out loss, log scale; written via a temp name."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(1, len(losses) + 1)
    ema, acc = [], losses[0]
    for x in losses:
        acc = 0.98 * acc + 0.02 * x
        ema.append(acc)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ax.plot(steps, losses, color="tab:blue", alpha=0.25, lw=0.7, label="train (per step)")
    ax.plot(steps, ema, color="tab:blue", lw=1.6, label="train (EMA 0.98)")
    if val:
        ax.plot(*zip(*val, strict=True), "o-", color="tab:orange", ms=3, label="held-out (fixed noise)")
    ax.set(xlabel="step", ylabel="flow-matching loss (normalised units)", yscale="log",
           title="compact sim policy: training loss")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def train(args: TrainSettings) -> dict:
    """Train, evaluate and write the checkpoint folder; returns the run's summary."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    config = replace(CompactFlowConfig(), image_size=args.image_size, width=args.width,
                     expert_layers=args.expert_layers, chunk_size=args.chunk_size)
    signature = run_signature(args)
    resume_dir = args.out / RESUME_DIR
    if args.resume and not (resume_dir / "state.json").is_file():
        raise FileNotFoundError(f"--resume: {resume_dir} holds no resume state (state.json); "
                                f"was the run started with --checkpoint-every?")
    t_load = time.perf_counter()
    frames = concat_demos([load_demos(d, config.image_size, config.cameras) for d in args.dataset])
    load_s = time.perf_counter() - t_load
    seeds: dict[str, list[int]] = {}
    for d in args.dataset:
        for task, v in recorded_seeds(d).items():
            seeds[task] = sorted(set(seeds.get(task, [])) | set(v))
    train_eps, held_eps = split_episodes(frames.episodes(), args.holdout, args.seed)
    train_idx = np.flatnonzero(np.isin(frames.episode_index, train_eps))
    held_idx = np.flatnonzero(np.isin(frames.episode_index, held_eps))
    normalizer = Normalizer.fit(frames.state[train_idx], frames.action[train_idx])
    policy = CompactFlowPolicy(config, normalizer)
    model = policy.model.train()
    batcher = Batcher(frames, policy)
    shift_px = config.image_size // 16 if args.shift_px is None else args.shift_px

    gen = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    val_pool = held_idx if len(held_idx) else train_idx
    val_idx = np.sort(rng.choice(val_pool, size=min(256, len(val_pool)), replace=False))
    val_inputs, val_actions, val_pad = batcher(val_idx)
    val_gen = torch.Generator().manual_seed(args.seed + 1)
    val_noise = torch.randn(val_actions.shape, generator=val_gen)
    val_t = sample_time(len(val_idx), val_gen)
    ema = EMA(model, args.ema) if args.ema > 0 else None

    def saved_weights() -> dict[str, torch.Tensor]:
        return ema.shadow if ema is not None else model.state_dict()

    def val_loss() -> float:  # of the weights that are saved
        trained = {k: v.clone() for k, v in model.state_dict().items()}
        model.load_state_dict(saved_weights())
        model.eval()
        with torch.no_grad():
            prefix = model.encode_prefix(*val_inputs)
            loss = model.flow_loss(prefix, val_actions, val_noise, val_t, val_pad).item()
        model.load_state_dict(trained)
        model.train()
        return loss

    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)

    def lr_at(step: int) -> float:  # linear warm-up, cosine decay to 10 %
        if step < args.warmup_steps:
            return args.lr * (step + 1) / args.warmup_steps
        frac = (step - args.warmup_steps) / max(1, args.steps - args.warmup_steps)
        return args.lr * (0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, frac))))

    def run_summary(step: int, losses: list[float], val: list, train_s: float) -> dict:
        return {
            "command": args.command,
            "seed": args.seed, "steps": step, "steps_planned": args.steps, "batch_size": args.batch_size,
            "flow_samples": args.flow_samples, "lr": args.lr, "shift_px": shift_px, "ema": args.ema,
            "threads": args.threads, "dataset": [str(d) for d in args.dataset], "demo_seeds": seeds,
            "episodes": {"train": [int(e) for e in train_eps], "held_out": [int(e) for e in held_eps]},
            "frames": {"train": int(len(train_idx)), "held_out": int(len(held_idx))},
            "tasks": frames.tasks, "parameters": count_parameters(model).total,
            "load_s": load_s, "train_s": train_s,
            "final_train_loss_mean_last_100": float(np.mean(losses[-100:])) if losses else None,
            "held_out_loss_initial": val[0][1], "held_out_loss_final": val[-1][1],
        }

    def save_with_graphs(folder: Path, summary: dict) -> None:
        # The ONNX graphs the loop samples through (policy.compact_onnx), checked against the model.
        policy.save(folder, extra={"training": summary})
        compact_onnx.export(policy, folder)

    def write_checkpoint(folder: Path, step: int, losses: list[float], val: list, train_s: float) -> dict:
        summary = run_summary(step, losses, val, train_s)
        trained = {k: v.clone() for k, v in model.state_dict().items()}
        model.load_state_dict(saved_weights())
        save_with_graphs(folder, summary)
        model.load_state_dict(trained)
        return summary

    start, losses, val, train_s_before = 0, [], [], 0.0
    if args.resume:
        start, losses, val, train_s_before = load_resume(resume_dir, model, ema, opt, gen, rng, signature)
    else:
        val = [(0, val_loss())]
    r = args.flow_samples
    t0, cpu0 = time.perf_counter(), time.process_time()
    bar = tqdm(range(start, args.steps), desc="train-policy", mininterval=2.0, file=sys.stderr,
               initial=start, total=args.steps)
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        idx = rng.choice(train_idx, size=args.batch_size, replace=len(train_idx) < args.batch_size)
        inputs, actions, pad = batcher(idx, shift_px, gen)
        prefix = model.encode_prefix(*inputs).repeat_interleave(r)
        actions, pad = actions.repeat_interleave(r, 0), pad.repeat_interleave(r, 0)
        noise = torch.randn(actions.shape, generator=gen)
        loss = model.flow_loss(prefix, actions, noise, sample_time(len(actions), gen), pad)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if ema is not None:
            ema.update(model, step)
        losses.append(loss.item())
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            val.append((step + 1, val_loss()))
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", held_out=f"{val[-1][1]:.4f}")
        if args.checkpoint_every and (step + 1) % args.checkpoint_every == 0 and step + 1 < args.steps:
            elapsed = train_s_before + time.perf_counter() - t0
            write_checkpoint(args.out / f"step-{step + 1:06d}", step + 1, losses, val, elapsed)
            save_resume(resume_dir, step + 1, model, ema, opt, gen, rng, losses, val, elapsed, signature)
    train_s, train_cpu_s = train_s_before + time.perf_counter() - t0, time.process_time() - cpu0
    model.load_state_dict(saved_weights())
    model.eval()

    eval_pool = held_idx if len(held_idx) else train_idx
    eval_idx = np.sort(rng.choice(eval_pool, size=min(args.eval_frames, len(eval_pool)), replace=False))
    t_eval = time.perf_counter()
    evaluation = evaluate_candidates(policy, frames, eval_idx, args.eval_k, args.seed + 2)
    evaluation["held_out"] = bool(len(held_idx))
    evaluation["eval_s"] = time.perf_counter() - t_eval

    summary = {**run_summary(args.steps, losses, val, train_s), "train_cpu_s_this_process": train_cpu_s}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "train_log.json", {**summary, "loss": losses, "held_out_loss": val})
    write_json_atomic(args.out / "eval.json", evaluation)
    plot_loss(args.out / "loss.png", losses, val)
    save_with_graphs(args.out, summary)
    shutil.rmtree(resume_dir, ignore_errors=True)  # the run is complete
    return {**summary, "eval": evaluation}
