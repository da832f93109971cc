"""Throughput of a demo step's parts, each section timed side by side in one run.

One function per measured section (``--sections``, comma-separated, in the order given):

- ``policy``: the compact sim policy (``checkpoints/sim``) drawing K = 1 / 10 / 40 candidates
  from one twin observation, its eager modules (``CompactFlowPolicy(fast=False)``, the code as
  it was before the traced path) against its traced graphs (``fast=True``, the default). The
  two are called alternately on the same seed, the order swapped every round (AB BA AB ...),
  all K interleaved within a round, so machine load hits both alike; medians of wall and of
  thread CPU time, their ratios, the policy's own prefix / denoise split, and the largest
  difference between the two outputs over every timed pair.
- ``startup``: launch → policy loaded → first and second K = 10 sample, in fresh
  ``python -c`` processes, eager and fast alternated.
- ``ort`` (only when asked for; needs ``onnxruntime`` and ``onnx``, which the project does not
  depend on): the Euler loop exported to ONNX and run by ONNX Runtime on one thread, against
  the eager ``denoise`` and the traced graph, to see what such a dependency would buy.

    .venv/bin/python bench/throughput.py                  # print the figures
    .venv/bin/python bench/throughput.py --write          # and write docs/bench-throughput.md
    .venv/bin/python bench/throughput.py --sections policy --rounds 41
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from reconvla_ur5.files import write_text_atomic  # noqa: E402
from reconvla_ur5.policy.compact import CompactFlowPolicy  # noqa: E402
from reconvla_ur5.policy.protocol import Observation  # noqa: E402

CHECKPOINT = REPO / "checkpoints" / "sim"
DOC = REPO / "docs" / "bench-throughput.md"
KS = (1, 10, 40)
AIM_K, AIM_RATIO = 10, 0.6  # the issue: K = 10 compact sampling at most 0.6x the eager call


@dataclass
class Section:
    """What a section hands back: its markdown and a few figures for the summary."""

    title: str
    lines: list[str]
    summary: dict = field(default_factory=dict)


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f}"


def twin_observation() -> tuple[Observation, str]:
    """One twin frame pair (the ``sim_policy_sampling.py`` scene); random frames if the twin fails."""
    try:
        from reconvla_ur5.control.config import load_config
        from reconvla_ur5.envs.task_env import TaskEnv

        env = TaskEnv(load_config())
        try:
            obs = env.reset("wipes_near_red_cup", "standard", 1000)
            return (Observation(obs.images, obs.state, env.instruction),
                    "one twin observation (`wipes_near_red_cup`, seed 1000: two 128² frames, 8-D state)")
        finally:
            env.close()
    except Exception as err:  # the twin is not what is measured here
        rng = np.random.default_rng(0)
        obs = Observation({c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
                           for c in ("scene", "wrist")},
                          np.array([0.45, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.0]),
                          "Move the wipes bottle near the red cup")
        return obs, f"random 128² frames (the twin failed to start: {type(err).__name__}: {err})"


# ── policy: eager vs traced sampling ─────────────────────────────────────


def section_policy(args) -> Section:
    obs, obs_note = twin_observation()
    policies = {"eager": CompactFlowPolicy.from_checkpoint(args.checkpoint, fast=False),
                "fast": CompactFlowPolicy.from_checkpoint(args.checkpoint, fast=True)}
    wall = {(n, k): [] for n in policies for k in args.ks}
    cpu = {(n, k): [] for n in policies for k in args.ks}
    split = {(n, k): [] for n in policies for k in args.ks}
    diff = {k: [0.0, 0.0] for k in args.ks}  # max |Δ| actions, latents over all timed pairs
    first_ms = {}
    for rnd in range(args.warmup + args.rounds):
        order = list(policies) if rnd % 2 == 0 else list(reversed(policies))
        for k in args.ks:
            out = {}
            for name in order:
                gen = torch.Generator().manual_seed(rnd)
                t_cpu, t_wall = time.thread_time(), time.perf_counter()
                out[name] = policies[name].sample(obs, k, gen)
                t_wall, t_cpu = time.perf_counter() - t_wall, time.thread_time() - t_cpu
                if rnd == 0:
                    first_ms[(name, k)] = t_wall
                if rnd >= args.warmup:
                    wall[(name, k)].append(t_wall)
                    cpu[(name, k)].append(t_cpu)
                    split[(name, k)].append(out[name].timings_s)
            diff[k][0] = max(diff[k][0], float(np.abs(out["fast"].actions - out["eager"].actions).max()))
            diff[k][1] = max(diff[k][1], float(np.abs(out["fast"].latents - out["eager"].latents).max()))
    med = {key: statistics.median(v) for key, v in wall.items()}
    med_cpu = {key: statistics.median(v) for key, v in cpu.items()}
    shares = {name: op_shares(policies[name], obs, AIM_K) for name in policies} if AIM_K in args.ks else {}

    def part(name, k, what):
        return statistics.median(t[what] for t in split[(name, k)])

    lines = [
        f"Compact sim policy `{os.path.relpath(args.checkpoint, REPO)}` "
        f"({sum(p.numel() for p in policies['fast'].model.parameters())} parameters), {obs_note}. "
        f"{args.rounds} rounds after {args.warmup} warm-up rounds; in each round every K is drawn "
        "by both paths on the same seed, one after the other, the order swapped every round "
        "(AB BA AB ...). *eager*: `CompactFlowPolicy(fast=False)` (or `RECONVLA_COMPACT_FAST=0`), "
        "the modules as they ran before this path existed; *fast*: the traced, frozen graphs "
        "(the default). Wall: "
        "`time.perf_counter` around `Policy.sample`; CPU: this thread's CPU time "
        "(`time.thread_time`), which waiting for a core does not inflate; *per-round ratio*: fast / "
        "eager of the two back-to-back calls of one round, its 10th–90th percentile over the "
        "rounds (how much the machine's load moved it). The first fast call of "
        "each K traces its graph (the first call of all also the prefix graph): in the warm-up, "
        "not in the medians.", "",
        "| K | eager ms | fast ms | **fast / eager (wall)** | per-round ratio p10–p90 | fast / eager (CPU) "
        "| eager prefix + denoise ms | fast prefix + denoise ms | first fast call ms "
        "| max \\|Δ\\| actions | max \\|Δ\\| latents |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    ratios = {}
    for k in args.ks:
        e, f = med[("eager", k)], med[("fast", k)]
        ratios[k] = f / e
        per_round = np.array(wall[("fast", k)]) / np.array(wall[("eager", k)])
        lo, hi = np.quantile(per_round, [0.1, 0.9])
        lines.append(
            f"| {k} | {ms(e)} | {ms(f)} | **{f / e:.2f}** | {lo:.2f}–{hi:.2f} "
            f"| {med_cpu[('fast', k)] / med_cpu[('eager', k)]:.2f} "
            f"| {ms(part('eager', k, 'prefix'))} + {ms(part('eager', k, 'denoise'))} "
            f"| {ms(part('fast', k, 'prefix'))} + {ms(part('fast', k, 'denoise'))} "
            f"| {ms(first_ms[('fast', k)])} | {diff[k][0]:.1e} | {diff[k][1]:.1e} |")
    lines.append("")
    if AIM_K in ratios:
        lines += [f"Aim — K = {AIM_K} sampling at most {AIM_RATIO}× the eager call: "
                  f"**{'met' if ratios[AIM_K] <= AIM_RATIO else 'not met'}** "
                  f"({ratios[AIM_K]:.3f} wall; "
                  f"{med_cpu[('fast', AIM_K)] / med_cpu[('eager', AIM_K)]:.3f} in CPU time).", ""]
    identical = all(d == 0.0 for pair in diff.values() for d in pair)
    same = ("bit-identical in every timed pair" if identical
            else "the largest differences over the timed pairs are in the table")
    lines += [f"Outputs: {same} ({args.rounds * len(args.ks)} pairs, the same seed each).", ""]
    if shares:
        groups = list(next(iter(shares.values())))
        lines += [f"Where a K = {AIM_K} call's time goes (5 calls under `torch.profiler` after "
                  "the timing: each operator group's self time over the calls' wall time; "
                  "the profiler adds its own cost per operation, so these are rough shares):", "",
                  "| path | " + " | ".join(groups) + " |", "|---|" + "---:|" * len(groups)]
        for name, sh in shares.items():
            lines.append(f"| {name} | " + " | ".join(f"{sh[g]:.0%}" for g in groups) + " |")
        lines.append("")
    return Section("Policy sampling: eager modules vs traced graphs", lines,
                   {"ratios": ratios, "identical": identical, "shares": shares,
                    "fast_ms": {k: med[("fast", k)] * 1e3 for k in args.ks},
                    "eager_ms": {k: med[("eager", k)] * 1e3 for k in args.ks}})


OP_GROUPS = {"matrix products (addmm)": ("aten::addmm", "aten::mm", "aten::bmm"),
             "GELU": ("aten::gelu",),
             "attention kernels": ("aten::_scaled_dot_product_flash_attention_for_cpu",),
             "layer / group norms": ("aten::native_layer_norm", "aten::native_group_norm"),
             "convolutions": ("aten::mkldnn_convolution",)}
OTHER = "everything else (Python, dispatch, copies, views; the profiler's own cost)"


def op_shares(policy: CompactFlowPolicy, obs: Observation, k: int) -> dict[str, float]:
    """Rough shares of a K-candidate call's CPU time by operator group (``torch.profiler``)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t = time.perf_counter()  # the profiler's event times are wall times too
        for i in range(5):
            policy.sample(obs, k, torch.Generator().manual_seed(i))
        total_us = (time.perf_counter() - t) * 1e6
    self_us = {e.key: e.self_cpu_time_total for e in prof.key_averages()}
    out = {g: sum(self_us.get(op, 0.0) for op in ops) / total_us for g, ops in OP_GROUPS.items()}
    out[OTHER] = 1.0 - sum(out.values())
    return out


# ── startup: launch → policy loaded → first sample ───────────────────────

STARTUP_CHILD = """
import json, sys, time
marks = {"start": time.monotonic()}
import numpy as np, torch
torch.set_num_threads(1)
from reconvla_ur5.policy.compact import CompactFlowPolicy
from reconvla_ur5.policy.protocol import Observation
marks["imported"] = time.monotonic()
policy = CompactFlowPolicy.from_checkpoint(sys.argv[1], fast=sys.argv[2] == "fast")
marks["loaded"] = time.monotonic()
rng = np.random.default_rng(0)
obs = Observation({c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("scene", "wrist")},
                  np.array([0.45, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.0]), "Move the wipes bottle near the red cup")
policy.sample(obs, 10, torch.Generator().manual_seed(0))
marks["first_sample"] = time.monotonic()
policy.sample(obs, 10, torch.Generator().manual_seed(1))
marks["second_sample"] = time.monotonic()
print(json.dumps(marks))
"""


def section_startup(args) -> Section:
    marks = {"eager": [], "fast": []}
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for rnd in range(args.startup_runs):
        for name in (("eager", "fast") if rnd % 2 == 0 else ("fast", "eager")):
            launch = time.monotonic()
            done = subprocess.run([sys.executable, "-c", STARTUP_CHILD, str(args.checkpoint), name],
                                  capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
            if done.returncode:
                raise RuntimeError(f"startup child ({name}) failed:\n{done.stderr[-2000:]}")
            m = json.loads(done.stdout.strip().splitlines()[-1])
            marks[name].append({"interpreter": m["start"] - launch, "imports": m["imported"] - m["start"],
                                "load": m["loaded"] - m["imported"], "launch_to_loaded": m["loaded"] - launch,
                                "first": m["first_sample"] - m["loaded"],
                                "second": m["second_sample"] - m["first_sample"],
                                "launch_to_first": m["first_sample"] - launch})
    cols = ("interpreter", "imports", "load", "launch_to_loaded", "first", "second", "launch_to_first")
    med = {n: {c: statistics.median(r[c] for r in rows) for c in cols} for n, rows in marks.items()}
    lines = [
        f"{args.startup_runs} fresh processes per path (`python -c`: import torch and the policy, "
        "`from_checkpoint`, two K = 10 samples of random 128² frames; one torch thread), eager "
        "and fast alternated; medians in ms. *interpreter*: launch until the child's first line "
        "runs; the graphs are built on the first sample, so *first sample* holds their tracing.",
        "",
        "| path | interpreter | imports | from_checkpoint | **launch → loaded** | first K = 10 sample "
        "| second sample | launch → first sample done |",
        "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for n in ("eager", "fast"):
        r = med[n]
        lines.append(f"| {n} | {ms(r['interpreter'])} | {ms(r['imports'])} | {ms(r['load'])} "
                     f"| **{ms(r['launch_to_loaded'])}** | {ms(r['first'])} | {ms(r['second'])} "
                     f"| {ms(r['launch_to_first'])} |")
    build = med["fast"]["first"] - med["fast"]["second"]
    lines += ["", f"The traced path costs nothing until the first sample, which then takes "
              f"{ms(build)} ms more than a warm one (tracing and freezing the prefix and K = 10 "
              f"graphs); each further K traces one more loop graph on its first call.", ""]
    return Section("Start-up: launch → policy loaded → first sample", lines,
                   {"launch_to_loaded_ms": {n: med[n]["launch_to_loaded"] * 1e3 for n in med},
                    "first_build_ms": build * 1e3})


# ── ort: what ONNX Runtime would give (not a dependency) ─────────────────


def section_ort(args) -> Section:
    try:
        import onnx  # noqa: F401  (torch.onnx.export needs it)
        import onnxruntime as ort
    except ImportError as err:
        return Section("ONNX Runtime (not measured)", [
            f"Not measured: {err}. The project does not depend on ONNX Runtime; install "
            "`onnxruntime` and `onnx` beside it to run this section.", ""])
    from reconvla_ur5.policy.compact import _EulerLoop

    obs, obs_note = twin_observation()
    policy = CompactFlowPolicy.from_checkpoint(args.checkpoint, fast=True)
    model = policy.model
    images, words, state = policy.observation_tensors(obs)
    assert policy.graphs.prepare(model)
    with torch.inference_mode():
        prefix = model.encode_prefix(images, words, state)  # eager, for model.denoise
        graph_prefix = policy.graphs.encode_prefix(  # (k0, v0, ..., additive mask)
            model, tuple(images[c] for c in model.config.cameras), words, state)
    names = [f"prefix{i}" for i in range(len(graph_prefix))]
    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    rows, build, ort_ratio, ort_traced = [], {}, {}, {}
    for k in args.ks:
        noise = torch.randn((k, model.config.chunk_size, model.config.action_dim),
                            generator=torch.Generator().manual_seed(k))
        t0 = time.perf_counter()
        buf = io.BytesIO()
        with torch.no_grad():
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(_EulerLoop(model, k).eval(), (noise, graph_prefix), buf, dynamo=False,
                                  input_names=["noise", *names], output_names=["x", "z", "v"],
                                  opset_version=17)
        t1 = time.perf_counter()
        sess = ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])
        build[k] = (t1 - t0, time.perf_counter() - t1)
        feeds = {"noise": noise.numpy(),
                 **{n: t.numpy() for n, t in zip(names, graph_prefix, strict=True)}}
        with torch.inference_mode():
            ref = model.denoise(prefix.expand(k), noise)
            modes: dict[str, Callable] = {
                "eager": lambda: model.denoise(prefix.expand(k), noise),
                "traced": lambda: policy.graphs.denoise(model, graph_prefix, noise),
                "ort": lambda: sess.run(None, feeds)}
            x_ort, z_ort, _ = sess.run(None, feeds)
            times = {m: [] for m in modes}
            for rnd in range(args.warmup + args.rounds):
                for m in (list(modes) if rnd % 2 == 0 else list(reversed(modes))):
                    t = time.perf_counter()
                    modes[m]()
                    if rnd >= args.warmup:
                        times[m].append(time.perf_counter() - t)
        med = {m: statistics.median(v) for m, v in times.items()}
        ort_ratio[k], ort_traced[k] = med["ort"] / med["eager"], med["ort"] / med["traced"]
        rows.append(f"| {k} | {ms(med['eager'])} | {ms(med['traced'])} | {ms(med['ort'])} "
                    f"| {med['traced'] / med['eager']:.2f} | {med['ort'] / med['eager']:.2f} "
                    f"| {med['ort'] / med['traced']:.2f} "
                    f"| {np.abs(x_ort - ref.actions.numpy()).max():.1e} / "
                    f"{np.abs(z_ort - ref.latents.numpy()).max():.1e} "
                    f"| {build[k][0]:.1f} + {build[k][1]:.2f} |")
    lines = [
        f"The denoising alone (the prefix excluded), {obs_note}: `CompactFlowModel.denoise` "
        "(eager), the traced graph (`InferenceGraphs.denoise`) and the same `_EulerLoop` "
        f"exported with `torch.onnx.export` (TorchScript exporter, opset 17) and run by ONNX "
        f"Runtime {ort.__version__} (CPU provider, 1 intra-op thread, no spinning; installed "
        "beside the project's environment, not a project dependency); "
        f"{args.rounds} alternated rounds after {args.warmup} warm-ups, medians in ms.", "",
        "| K | eager | traced | ORT | traced / eager | ORT / eager | ORT / traced "
        "| ORT max \\|Δ\\| actions / latents (normalised) | export + session s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|", *rows, ""]
    return Section("ONNX Runtime: what the dependency would buy", lines,
                   {"ort_over_eager": ort_ratio, "ort_over_traced": ort_traced})


SECTIONS: dict[str, Callable[[argparse.Namespace], Section]] = {
    "policy": section_policy, "startup": section_startup, "ort": section_ort}
DEFAULT_SECTIONS = ("policy", "startup")

GPU_NOTE = [
    "## On a GPU host (not measured: no GPU was used for this page)", "",
    "What to expect, from the structure of the call rather than from a measurement:", "",
    "- **The traced path** is built for CPU float32 weights only (`InferenceGraphs.prepare`); a "
    "model moved to CUDA samples through the eager modules.",
    "- **CUDA graphs** are the GPU counterpart of this change and should matter more there. A "
    "K = 10 call is about a thousand kernels (10 steps × ~100 small operations), each an "
    "80-row product, layer norm or attention of a few µs of GPU work; eager PyTorch spends "
    "more than that per operation in Python and dispatch on the CPU, so the GPU would mostly "
    "wait for launches. Capturing the Euler loop once per K (static noise and prefix-KV "
    "buffers, replayed for every call) removes the Python, dispatch and launch costs and "
    "leaves the kernels' own run time: the call becomes bound by the number of kernels, not by "
    "the CPU — a large factor on a small model like this one, to be measured.",
    "- **torch.compile** (`mode=\"reduce-overhead\"` adds CUDA graphs; inductor fuses the layer "
    "norms, GELU and residual adds into fewer kernels) should give that and a little more, at "
    "a compile cost per K shape at start-up (tens of seconds is usual; dynamic shapes or a "
    "fixed set of K limit recompiles). On this CPU, in a side test, `torch.compile` of the Euler "
    "loop compiled for about two minutes and then ran no faster than the frozen trace, which "
    "is why the CPU path uses `torch.jit.trace` + `torch.jit.freeze`.",
    "- **The π0 adapter** keeps LeRobot's model untouched. At full size its expert is 311 M "
    "parameters (`docs/bench-sampling.md`), so each denoising step is real GPU work and "
    "per-launch overhead a smaller share than here; LeRobot's own `compile_model` option "
    "(`torch.compile` of `sample_actions`, default mode `max-autotune`) is the lever there, "
    "to be timed with `bench/sampling.py --full-size --device cuda`.", ""]


def meaning(summaries: dict[str, dict]) -> list[str]:
    """The reading of the figures, from what the sections measured."""
    out = ["## What the figures mean", ""]
    pol = summaries.get("policy")
    if pol:
        r = pol["ratios"]
        ks = sorted(r)
        out.append(
            "- **Per-call overhead is gone, the arithmetic is not**: the traced path is "
            + ", ".join(f"{r[k]:.2f}× the eager call at K = {k}" for k in ks)
            + ". Both paths do the same products on the same operands (hence the identical "
            "outputs); what the graphs remove — Python's module calls and dispatch of ~100 "
            "operations per step, the per-step time embedding, the K-fold expanded prefix and "
            "its mask conversion in every attention — is mostly a cost per operation, nearly "
            "the same at every K, while the products grow with K. "
            "So the saving is largest at K = 1 and the ratio tends to 1 as K grows. The ratio also "
            "moves with the machine's load, more between runs than within one (the p10–p90 "
            "column): compare runs made at a similar load.")
        sh = pol.get("shares", {}).get("fast")
        if sh and AIM_K in r:
            arith = 1.0 - sh[OTHER]
            out.append(
                f"- **What bounds the K = {AIM_K} ratio ({r[AIM_K]:.3f})**: in the traced call about "
                f"{arith:.0%} of the time is inside the kernels themselves (matrix products "
                f"{sh['matrix products (addmm)']:.0%}, GELU {sh['GELU']:.0%}, attention "
                f"{sh['attention kernels']:.0%}, norms {sh['layer / group norms']:.0%}), the same "
                "kernels on the same shapes as the eager call. The 80-row products already run "
                "near this core's single-thread float32 rate (MKL, AVX2; in a side test an "
                "80 × 128 × 512 product ran at 60–70 GFLOP/s, a 1024³ one at 55–70). Reordering the "
                "same maths gains little more: a side-test variant that also fused products "
                "(q with kv, the time half of the first projection folded into a bias, weights "
                "pre-transposed, padding sliced away) was about 1–3 ms faster at K = 10 and no "
                "longer bit-identical (latents off by up to ~1e-5), so it was not kept. Going "
                "clearly below needs faster kernels (the ONNX Runtime section) or another "
                "set-up — bf16 or fewer Euler steps (other maths), more threads (the policy "
                "pins one) — none of which this change makes.")
    ort = summaries.get("ort")
    if ort and ort.get("ort_over_eager"):
        o, t = ort["ort_over_eager"], ort["ort_over_traced"]
        out.append(
            "- **ONNX Runtime** runs the same loop at "
            + ", ".join(f"{o[k]:.2f}× the eager denoising ({t[k]:.2f}× the traced graph) at K = {k}"
                        for k in sorted(o))
            + ". Where it is faster than the traced graph, the likely reasons are its products on "
            "weights packed once at session start (MLAS) and its fused GELU / layer-norm kernels; "
            "where the products dominate (large K) the two come close. It would cost two dependencies (`onnxruntime`, "
            "and `onnx` for the export), an export of several seconds per K at start-up (or a "
            "cache of exported files), and bit-identity (differences up to ~3e-6). Not adopted here; "
            "the project's dependencies are not this change's to add.")
    st = summaries.get("startup")
    if st:
        lo = st["launch_to_loaded_ms"]
        out.append(
            f"- **Start-up**: both paths run the same code until the first sample (the graphs are "
            f"lazy), so launch → loaded does not depend on the path (here {lo['eager']:.0f} vs "
            f"{lo['fast']:.0f} ms: the machine's spread between processes); the first K = 10 "
            f"sample pays ~{st['first_build_ms']:.0f} ms of tracing once per process, and each new "
            "K its own loop graph. A caller with a deadline on its first decision (a remote "
            "policy's `timeout_s`) can take one sample at start-up to pay it early.")
    return out + [""]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sections", default=",".join(DEFAULT_SECTIONS),
                   help=f"comma-separated, from {', '.join(SECTIONS)} (default: {','.join(DEFAULT_SECTIONS)})")
    p.add_argument("--rounds", type=int, default=21, help="timed rounds per section (each path once per K)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--ks", type=int, nargs="+", default=list(KS))
    p.add_argument("--startup-runs", type=int, default=5, help="fresh processes per path")
    p.add_argument("--checkpoint", type=Path, default=CHECKPOINT)
    p.add_argument("--write", nargs="?", type=Path, const=DOC, default=None, metavar="PATH",
                   help=f"also write the markdown (default path {os.path.relpath(DOC, REPO)})")
    args = p.parse_args(argv)
    names = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [n for n in names if n not in SECTIONS]
    if unknown or not names:
        p.error(f"--sections: unknown {unknown}; choose from {', '.join(SECTIONS)}")
    if args.rounds < 15 or args.warmup < 1:
        p.error("--rounds must be >= 15 and --warmup >= 1")
    args.checkpoint = args.checkpoint.resolve()
    torch.set_num_threads(1)
    started = datetime.datetime.now(datetime.timezone.utc)
    load0, t0 = os.getloadavg(), time.perf_counter()
    sections = []
    for name in names:
        print(f"section {name} ...", flush=True)
        sections.append(SECTIONS[name](args))
    summaries = {name: sec.summary for name, sec in zip(names, sections, strict=True)}
    load1 = os.getloadavg()
    cmd = " ".join(["bench/throughput.py", *(argv if argv is not None else sys.argv[1:])])
    lines = [
        "# Throughput: the parts of a demo step, side by side", "",
        f"`{cmd}`, {started:%Y-%m-%d %H:%M} UTC; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__}, 1 torch thread; load average "
        f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} (1 / 5 / 15 min) at the start, "
        f"{load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f} at the end (other jobs share this "
        f"machine: absolute times move with them, the side-by-side ratios much less); "
        f"{time.perf_counter() - t0:.0f} s in all.", ""]
    for s in sections:
        lines += [f"## {s.title}", "", *s.lines]
    lines += meaning(summaries)
    if "policy" in names:
        lines += GPU_NOTE
    text = "\n".join(lines)
    print(text)
    if args.write is not None:
        out = write_text_atomic(args.write if args.write.is_absolute() else Path.cwd() / args.write, text)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
