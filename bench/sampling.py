"""Sampling latency of K candidates: K=1, K=10 as ten calls, K=10 in one shared-prefix call.

Times both policies behind the Policy protocol — the reduced π0 (LeRobot's classes, random
weights) and the compact sim policy (random weights through its constructor) — side by side
in one run, interleaving the modes so that machine load hits them alike, and writes the
medians, their ratios and the full-size FLOP arithmetic to ``docs/bench-sampling.md``.

    .venv/bin/python bench/sampling.py                       # CPU, 1 thread (the default)
    .venv/bin/python bench/sampling.py --full-size --device cuda
        # full-size π0 architecture, random bf16 weights, on a GPU -> docs/bench-sampling-full-size.md
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reconvla_ur5.conventions import CAMERAS  # noqa: E402
from reconvla_ur5.policy.pi0 import Pi0Adapter  # noqa: E402
from reconvla_ur5.policy.pi0_arch import build_pi0_policy  # noqa: E402
from reconvla_ur5.policy.pi0_io import Pi0IOMap  # noqa: E402
from reconvla_ur5.policy.pi0_reduced import (REDUCED_ARCH, build_byte_tokenizer,  # noqa: E402
                                             build_reduced_pi0, make_pi0_processors,
                                             sim_dataset_stats, sim_pi0_config)
from reconvla_ur5.policy.protocol import Observation, Policy  # noqa: E402
from reconvla_ur5.files import write_text_atomic  # noqa: E402

K = 10
# pi0_base's three cameras: two fed by ours, the third passed as LeRobot's masked empty image
# (it still runs through SigLIP and the prefix, as on the real deployment).
FULL_SIZE_CAMERAS = ("observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
                     "observation.images.right_wrist_0_rgb")
FULL_SIZE_TOKENS = 48  # LeRobot's PI0Config.tokenizer_max_length; prompts are padded to it
REPO = Path(__file__).resolve().parents[1]


def bench_observation() -> Observation:
    rng = np.random.default_rng(0)
    return Observation(images={name: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
                               for name in CAMERAS},
                       state=np.array([0.45, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.5]),
                       instruction="put the red cube near the blue bowl")


def time_modes(policy: Policy, obs: Observation, repeats: int, warmup: int = 2
               ) -> dict[str, dict[str, float]]:
    """Median seconds of each mode, the modes interleaved within every repeat."""
    gen = torch.Generator().manual_seed(0)
    split: dict[str, list[dict[str, float]]] = {"k1": [], "shared10": []}

    def k1():
        split["k1"].append(policy.sample(obs, 1, gen).timings_s)

    def ten_calls():
        for _ in range(K):
            policy.sample(obs, 1, gen)

    def shared10():
        split["shared10"].append(policy.sample(obs, K, gen).timings_s)

    modes: dict[str, Callable[[], None]] = {"k1": k1, "ten_calls": ten_calls,
                                            "shared10": shared10}
    walls: dict[str, list[float]] = {name: [] for name in modes}
    for rep in range(warmup + repeats):
        for name, run in modes.items():
            start = time.perf_counter()
            run()
            if rep >= warmup:
                walls[name].append(time.perf_counter() - start)
    out = {name: {"wall": statistics.median(values)} for name, values in walls.items()}
    for name, timings in split.items():
        for key in ("prefix", "denoise"):
            out[name][key] = statistics.median(t[key] for t in timings[warmup:])
    return out


def full_size_policy(device: str) -> Pi0Adapter:
    """The full π0 architecture (LeRobot's default sizes), random bf16 weights, on ``device``."""
    config = sim_pi0_config(224, FULL_SIZE_TOKENS, camera_keys=FULL_SIZE_CAMERAS,
                            device=device, dtype="bfloat16")
    policy = build_pi0_policy(config, None, device)
    pre, post = make_pi0_processors(policy.config, sim_dataset_stats(), build_byte_tokenizer())
    io_map = Pi0IOMap(cameras={"scene": FULL_SIZE_CAMERAS[0], "wrist": FULL_SIZE_CAMERAS[1]})
    return Pi0Adapter(policy, pre, post, io_map, where="full-size π0")


def pi0_flops(arch, n_cameras: int, n_lang: int) -> dict[str, float]:
    """Forward FLOPs of one prefix and of one denoising step at K=1 (2 per multiply-add).

    Builds the architecture on the meta device (no memory), counts the matmul parameters of
    each part and adds the attention products (QKᵀ and AV: 4·queries·keys·(heads·head_dim)).
    """
    config = sim_pi0_config(224, n_lang, camera_keys=FULL_SIZE_CAMERAS[:n_cameras])
    config.device = "meta"  # set after validation, which knows only real devices
    model = build_pi0_policy(config, arch, "meta").model
    pwe = model.paligemma_with_expert
    vision, lm = pwe.paligemma.model.vision_tower, pwe.paligemma.model.language_model
    expert = pwe.gemma_expert.model
    vcfg, tcfg, ecfg = vision.config, lm.config, expert.config

    def params(module, skip=()):
        return sum(p.numel() for name, p in module.named_parameters()
                   if not any(s in name for s in skip))

    img_tokens = (vcfg.image_size // vcfg.patch_size) ** 2
    prefix_tokens = n_cameras * img_tokens + n_lang
    suffix_tokens = 1 + config.chunk_size
    vision_f = n_cameras * (2 * params(vision, ("position_embedding",)) * img_tokens
                            + 4 * img_tokens ** 2 * vcfg.hidden_size * vcfg.num_hidden_layers)
    vision_f += n_cameras * 2 * params(pwe.paligemma.model.multi_modal_projector) * img_tokens
    attn_width = tcfg.num_attention_heads * tcfg.head_dim
    lm_f = (2 * params(lm, ("embed_tokens",)) * prefix_tokens
            + 4 * prefix_tokens ** 2 * attn_width * tcfg.num_hidden_layers)
    heads = sum(params(m) for m in (model.state_proj, model.action_in_proj, model.action_out_proj,
                                    model.action_time_mlp_in, model.action_time_mlp_out))
    step_f = (2 * (params(expert) + heads) * suffix_tokens
              + 4 * suffix_tokens * (prefix_tokens + suffix_tokens)
              * ecfg.num_attention_heads * ecfg.head_dim * ecfg.num_hidden_layers)
    return {"vision_params": params(vision), "lm_params": params(lm, ("embed_tokens",)),
            "expert_params": params(expert), "prefix_tokens": prefix_tokens,
            "suffix_tokens": suffix_tokens, "prefix_flops": vision_f + lm_f,
            "vision_flops": vision_f, "lm_flops": lm_f, "step_flops": step_f,
            "steps": config.num_inference_steps}


def flop_ratios(f: dict[str, float]) -> dict[str, float]:
    prefix, chunk = f["prefix_flops"], f["steps"] * f["step_flops"]
    return {"k1": prefix + chunk, "ten_calls": K * (prefix + chunk), "shared10": prefix + K * chunk}


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f}"


def table(name: str, res: dict[str, dict[str, float]]) -> list[str]:
    ten, shared, k1 = res["ten_calls"]["wall"], res["shared10"]["wall"], res["k1"]["wall"]
    return [
        f"### {name}", "",
        "| mode | median ms | prefix ms | denoise ms | / ten calls |",
        "|---|---:|---:|---:|---:|",
        f"| K=1, one call | {ms(k1)} | {ms(res['k1']['prefix'])} | {ms(res['k1']['denoise'])} "
        f"| {k1 / ten:.3f} |",
        f"| K=10 as ten K=1 calls | {ms(ten)} | | | 1.000 |",
        f"| K=10, one shared-prefix call | {ms(shared)} | {ms(res['shared10']['prefix'])} "
        f"| {ms(res['shared10']['denoise'])} | **{shared / ten:.3f}** |", "",
        f"Ratios: shared K=10 / ten calls = **{shared / ten:.2f}**; ten calls / K=1 = "
        f"{ten / k1:.2f}; shared K=10 / K=1 = {shared / k1:.2f}.", ""]


def flop_section(f: dict[str, float]) -> list[str]:
    r = flop_ratios(f)
    tf = 1e12
    return [
        "## What to expect on the full-size π0 (FLOP arithmetic)", "",
        "Counted on the full LeRobot 0.6.1 architecture built on the meta device "
        "(`pi0_flops` in this bench; 2 FLOPs per multiply-add, matmul parameters plus the "
        "attention products, embeddings excluded):", "",
        f"- prefix: {f['prefix_tokens']} tokens (3 cameras × 256 SigLIP patches + "
        f"{FULL_SIZE_TOKENS} padded prompt tokens; pi0_base's unused third camera is masked "
        f"but still computed) through SigLIP ({f['vision_params'] / 1e6:.0f} M parameters) and "
        f"Gemma-2B ({f['lm_params'] / 1e9:.2f} B without its embedding): "
        f"{f['vision_flops'] / tf:.2f} + {f['lm_flops'] / tf:.2f} = "
        f"**{f['prefix_flops'] / tf:.2f} TFLOP**, once per observation;",
        f"- one denoising step: {f['suffix_tokens']} tokens (state + 50 actions) through the "
        f"{f['expert_params'] / 1e6:.0f} M-parameter expert, attending to the cached prefix: "
        f"{f['step_flops'] / 1e9:.1f} GFLOP per candidate; {f['steps']} steps = "
        f"**{f['steps'] * f['step_flops'] / tf:.2f} TFLOP** per candidate.", "",
        f"So K=1 costs {r['k1'] / tf:.2f} TFLOP, ten calls {r['ten_calls'] / tf:.1f} TFLOP and "
        f"one shared-prefix K=10 call {r['shared10'] / tf:.2f} TFLOP: a compute-bound ratio of "
        f"**{r['shared10'] / r['ten_calls']:.2f}** (shared K=10 ≈ "
        f"{r['shared10'] / r['k1']:.1f}× a K=1 call). The prefix is "
        f"{f['prefix_flops'] / r['k1']:.0%} of a K=1 call, so sharing it is where the saving is.",
        "",
        "On a GPU in bf16 the ratio should be at or below this figure: a 51-token expert pass "
        "at K=1 is bound by weight reads and kernel launches, not FLOPs, so batching K=10 "
        "candidates into 510 tokens costs much less than 10× a step; the shared K=10 call "
        "then lands nearer one K=1 call than the FLOP count says. Two costs grow with K "
        "regardless: LeRobot 0.6.1 clones the KV cache of the whole prefix for every step "
        "(K × 18 layers × prefix tokens × 2 × 256 values per step), and the repeated cache "
        "itself (`batch_repeat_interleave`) takes K× the prefix's cache memory.", ""]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed repeats per mode")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (π0 only)")
    parser.add_argument("--full-size", action="store_true",
                        help="time the full-size π0 architecture (random bf16 weights) only")
    parser.add_argument("--out", type=Path, default=None,
                        help="markdown output (default docs/bench-sampling.md, or "
                             "docs/bench-sampling-full-size.md with --full-size)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be >= 1")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: no CUDA device on this machine")
    torch.set_num_threads(args.threads)
    out = args.out or REPO / "docs" / ("bench-sampling-full-size.md" if args.full_size
                                       else "bench-sampling.md")
    obs = bench_observation()
    load_start = os.getloadavg()[0]
    results: dict[str, dict] = {}
    notes: list[str] = []
    if args.full_size:
        results["π0, full-size architecture (random weights, bf16)"] = time_modes(
            full_size_policy(args.device), obs, args.repeats)
    else:
        if args.device != "cpu":
            parser.error("the reduced π0 is benchmarked on the CPU; use --full-size for a GPU")
        bundle = build_reduced_pi0(seed=0)
        pi0 = Pi0Adapter(bundle.policy, bundle.preprocessor, bundle.postprocessor, bundle.io_map)
        n_params = sum(p.numel() for p in bundle.policy.parameters())
        label = f"π0, reduced ({n_params / 1e3:.0f} k parameters, LeRobot classes, random weights)"
        policies: dict[str, Policy] = {label: pi0}
        try:
            from reconvla_ur5.policy.compact import CompactFlowConfig, CompactFlowPolicy
        except ImportError as err:
            notes.append(f"The compact sim policy was not timed: {err}.")
        else:
            torch.manual_seed(0)
            compact = CompactFlowPolicy(CompactFlowConfig())
            c_params = sum(p.numel() for p in compact.model.parameters())
            policies[f"compact sim policy ({c_params / 1e3:.0f} k parameters, random weights, "
                     f"H={compact.chunk_size})"] = compact
        for name, policy in policies.items():
            print(f"timing {name} ...", flush=True)
            results[name] = time_modes(policy, obs, args.repeats)

    lines = ["# Sampling latency: K candidates from one observation", "",
             f"`bench/sampling.py{' --full-size' if args.full_size else ''}"
             f"{' --device ' + args.device if args.device != 'cpu' else ''}`, "
             f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC. "
             f"Device: {args.device}"
             f"{' (' + torch.cuda.get_device_name() + ')' if args.device.startswith('cuda') else ''}"
             f"; CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"torch {torch.__version__}, {args.threads} torch thread(s); 1-min load average "
             f"{load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end (other "
             f"jobs share the machine; the interleaving keeps the ratios comparable); "
             f"median of {args.repeats} interleaved repeats after 2 warm-ups; two 128×128 "
             f"cameras, 8-D state, one instruction. Every figure is one call of "
             f"`Policy.sample` (pre- and post-processing included); prefix/denoise are the "
             f"policy's own `timings_s`.", ""]
    for name, res in results.items():
        lines += table(name, res)
    lines += notes + ([""] if notes else [])
    if not args.full_size:
        k1, ratio = results[label]["k1"], (results[label]["shared10"]["wall"]
                                           / results[label]["ten_calls"]["wall"])
        lines += [
            f"Aim — the shared-prefix K=10 call costs at most half of ten calls on the reduced "
            f"π0: **{'met' if ratio <= 0.5 else 'not met'}** ({ratio:.2f}).", "",
            "The reduced π0 keeps the real token layout (224² images, 14-px patches: 256 "
            "tokens per camera, a 64-token prompt, 51 suffix tokens, 10 Euler steps) with "
            f"widths of {REDUCED_ARCH.vlm.width} (VLM) and {REDUCED_ARCH.expert.width} "
            f"(expert). Its K=1 call is {k1['prefix'] / k1['wall']:.0%} prefix (the full-size "
            "π0's is about 91 % by FLOPs, below), and its batched denoising grows almost "
            "linearly with K: at these widths the expert's time is attention over the ~600 "
            "cached prefix keys in 8 heads, not its weights. Its ratio is therefore a "
            "pessimistic stand-in for the full size; the full-size balance is in the "
            "arithmetic below.", ""]
    lines += flop_section(pi0_flops(None, 3, FULL_SIZE_TOKENS))
    if not args.full_size:
        lines += [
            "## Not measured here", "",
            "No GPU was lent to this task: the full-size π0 in bf16 on a GPU at K=1 and K=10 "
            "was **not measured**. This command measures it (it builds the full architecture "
            "with random weights straight onto the GPU: about 16 GB of GPU memory at peak while the float32 initialisation is cast to bf16, 8 GB after) and "
            "writes `docs/bench-sampling-full-size.md`:", "",
            "    .venv/bin/python bench/sampling.py --full-size --device cuda --repeats 20", ""]
    write_text_atomic(out, "\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
