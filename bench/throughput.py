"""Throughput of the loop and its parts, each section timed side by side in one run (issue #18).

One function per measured section (``--sections``, comma-separated, in the order given):

- ``policy``: the compact sim policy (``checkpoints/sim``) drawing K = 1 / 10 / 40 candidates
  from one twin observation through its three paths: the eager modules
  (``CompactFlowPolicy(fast=False)``, the code as it was before issue #18), the traced graphs
  (``fast=True`` with the ONNX sessions set aside) and the checkpoint's ONNX graphs in ONNX
  Runtime (the default). They are called in turn on the same seed, the order rotated every
  round, all K interleaved within a round, so machine load hits them alike; medians of wall
  and of thread CPU time, their ratios to eager, the prefix / denoise split, and the largest
  difference from eager over every timed call.
- ``loop``: one seeded episode of ``reconvla-ur5 run`` (the default cell: twin, shipped policy,
  cqr, K = 10) in the baseline revision's tree (``--baseline-rev``, a temporary ``git
  worktree``) and in this working tree, alternated; the whole loop's wall time (the steps'
  ``timings_ms.step`` summed) and its parts.
- ``twin``: ``bench/throughput_twin.py``'s workers, the twin's controller per physics step and
  the lock-step servoL stream against bare ``mj_step`` on the same scene, baseline and new.
- ``startup``: ``bench/startup.py``'s measure, launch → first step of ``reconvla-ur5 run``, in
  both trees.

    .venv/bin/python bench/throughput.py                  # print the figures
    .venv/bin/python bench/throughput.py --write          # and write docs/bench-throughput.md
    .venv/bin/python bench/throughput.py --sections policy --rounds 41
"""

from __future__ import annotations

import argparse
import datetime
import glob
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
sys.path.insert(0, str(REPO / "bench"))  # throughput_twin.py and startup.py, sections of this run

import numpy as np  # noqa: E402
import torch  # noqa: E402

from reconvla_ur5.files import write_text_atomic  # noqa: E402
from reconvla_ur5.policy.compact import CompactFlowPolicy  # noqa: E402
from reconvla_ur5.policy.protocol import Observation  # noqa: E402

CHECKPOINT = REPO / "checkpoints" / "sim"
DOC = REPO / "docs" / "bench-throughput.md"
KS = (1, 10, 40)
BASELINE_REV = "135ecbf"  # the code when issue #18 was filed ("today's code")
# The aims: (section, what, how the ratio must compare, bound)
AIM_K, AIM_RATIO = 10, 0.6  # K = 10 compact sampling at most 0.6x the eager call
AIM_LOOP, AIM_SERVO, AIM_STARTUP = 0.4, 0.6, 0.6
PATHS = ("eager", "traced", "onnx")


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


def policy_paths(checkpoint: Path) -> dict:
    from reconvla_ur5.policy.compact_onnx import OnnxCompactPolicy

    onnx = OnnxCompactPolicy.open(checkpoint)
    if onnx is None:
        raise SystemExit(f"{checkpoint}: no ONNX graphs for its weights (reconvla-ur5 export-policy)")
    return {"eager": CompactFlowPolicy.from_checkpoint(checkpoint, fast=False),
            "traced": CompactFlowPolicy.from_checkpoint(checkpoint, fast=True), "onnx": onnx}


def section_policy(args) -> Section:
    obs, obs_note = twin_observation()
    policies = policy_paths(args.checkpoint)
    keys = [(n, k) for n in policies for k in args.ks]
    wall, cpu, split = ({key: [] for key in keys} for _ in range(3))
    diff = {key: [0.0, 0.0] for key in keys}  # max |Δ| from eager: actions, latents
    first_ms = {}
    for rnd in range(args.warmup + args.rounds):
        order = list(PATHS[rnd % 3:] + PATHS[:rnd % 3])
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
            for name in PATHS:
                d = diff[(name, k)]
                d[0] = max(d[0], float(np.abs(out[name].actions - out["eager"].actions).max()))
                d[1] = max(d[1], float(np.abs(out[name].latents - out["eager"].latents).max()))
    med = {key: statistics.median(v) for key, v in wall.items()}
    med_cpu = {key: statistics.median(v) for key, v in cpu.items()}
    shares = ({name: op_shares(policies[name], obs, AIM_K) for name in ("eager", "traced")}
              if AIM_K in args.ks else {})

    def part(name, k, what):
        return statistics.median(t[what] for t in split[(name, k)])

    lines = [
        f"Compact sim policy `{os.path.relpath(args.checkpoint, REPO)}` "
        f"({sum(p.numel() for p in policies['eager'].model.parameters())} parameters), {obs_note}. "
        f"{args.rounds} rounds after {args.warmup} warm-up rounds; in each round every K is drawn "
        "by the three paths on the same seed, one after the other, the order rotated every round. "
        "*eager*: `CompactFlowPolicy(fast=False)` (or `RECONVLA_COMPACT_FAST=0`), the modules as "
        "they ran before issue #18; *traced*: its traced, frozen TorchScript graphs (a checkpoint "
        "without ONNX graphs, or weights changed since loading); *onnx*: `OnnxCompactPolicy`, the "
        "checkpoint's exported graphs in ONNX Runtime (`policy/compact_onnx.py`; what the loop "
        "gets). All three draw the same noise from a `torch.Generator`. Wall: `time.perf_counter` "
        "around `Policy.sample`; CPU: this thread's CPU time (`time.thread_time`), which waiting for "
        "a core does not inflate; *per-round ratio*: path / eager of the calls of one round, its "
        "10th–90th percentile over the rounds (how much the machine's load moved it). The first "
        "traced call of each K traces its graph: in the warm-up, not in the medians. Differences: "
        "from the eager call on the same seed, unnormalised actions (m, rad; the grip is 0 / 1) "
        "and z_a.", "",
        "| K | path | ms | **/ eager (wall)** | per-round p10–p90 | / eager (CPU) | prefix + denoise ms "
        "| first call ms | max \\|Δ\\| actions | max \\|Δ\\| latents |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    ratios = {name: {} for name in PATHS}
    for k in args.ks:
        e = med[("eager", k)]
        for name in PATHS:
            f = med[(name, k)]
            ratios[name][k] = f / e
            per_round = np.array(wall[(name, k)]) / np.array(wall[("eager", k)])
            lo, hi = np.quantile(per_round, [0.1, 0.9])
            d = diff[(name, k)]
            lines.append(
                f"| {k} | {name} | {ms(f)} | **{f / e:.2f}** | {lo:.2f}–{hi:.2f} "
                f"| {med_cpu[(name, k)] / med_cpu[('eager', k)]:.2f} "
                f"| {ms(part(name, k, 'prefix'))} + {ms(part(name, k, 'denoise'))} "
                f"| {ms(first_ms[(name, k)])} | {d[0]:.1e} | {d[1]:.1e} |")
    lines.append("")
    if shares:
        groups = list(next(iter(shares.values())))
        lines += [f"Where a K = {AIM_K} call's time goes in the torch paths (5 calls under "
                  "`torch.profiler` after the timing: each operator group's self time over the calls' "
                  "wall time; the profiler adds its own cost per operation, so these are rough shares):", "",
                  "| path | " + " | ".join(groups) + " |", "|---|" + "---:|" * len(groups)]
        for name, sh in shares.items():
            lines.append(f"| {name} | " + " | ".join(f"{sh[g]:.0%}" for g in groups) + " |")
        lines.append("")
    return Section("Policy sampling: eager modules, traced graphs, ONNX Runtime", lines,
                   {"ratios": ratios, "shares": shares, "diff": diff,
                    "ms": {key: v * 1e3 for key, v in med.items()},
                    "aim": ("K = 10 compact sampling (the default path) / eager", ratios["onnx"].get(AIM_K),
                            "<=", AIM_RATIO)})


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


GPU_NOTE = [
    "## On a GPU host (not measured: no GPU was used for this page)", "",
    "What to expect, from the structure of the call rather than from a measurement:", "",
    "- **The ONNX and traced paths** are built for CPU float32 weights only (`InferenceGraphs.prepare`; "
    "the ONNX sessions use ORT's CPU provider and serve only the weights they were loaded with); a "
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
    "is why the CPU fallback path uses `torch.jit.trace` + `torch.jit.freeze`.",
    "- **The π0 adapter** keeps LeRobot's model untouched. At full size its expert is 311 M "
    "parameters (`docs/bench-sampling.md`), so each denoising step is real GPU work and "
    "per-launch overhead a smaller share than here; LeRobot's own `compile_model` option "
    "(`torch.compile` of `sample_actions`, default mode `max-autotune`) is the lever there, "
    "to be timed with `bench/sampling.py --full-size --device cuda`.", ""]


# ── the baseline's tree ──────────────────────────────────────────────────


class Trees:
    """The baseline revision checked out in a temporary ``git worktree`` (made on first use,
    removed at the end of the run) and this working tree."""

    def __init__(self, rev: str):
        self.rev, self._tmp = rev, None

    def get(self) -> dict[str, Path]:
        if self._tmp is None:
            import tempfile

            self._tmp = Path(tempfile.mkdtemp(prefix="throughput-old-")) / "tree"
            subprocess.run(["git", "worktree", "add", "--detach", str(self._tmp), self.rev], cwd=REPO,
                           check=True, capture_output=True)
        return {"baseline": self._tmp, "new": REPO}

    def close(self) -> None:
        if self._tmp is not None:
            import shutil

            subprocess.run(["git", "worktree", "remove", "--force", str(self._tmp)], cwd=REPO, capture_output=True,
                           check=False)  # the folder goes below either way
            shutil.rmtree(self._tmp.parent, ignore_errors=True)


def tree_env() -> dict[str, str]:
    from startup import _env

    return _env({"OMP_NUM_THREADS": "1"})


# ── loop: one seeded episode of `run`, baseline and new ─────────────────

LOOP_SEED = 7
LOOP_PARTS = ("observe", "policy_total", "cqr", "safety", "servo")


def run_episode(tree: Path, env: dict) -> dict:
    """One ``run`` episode in ``tree``: its steps' times (ms) and outcome."""
    import shutil
    import tempfile

    out = Path(tempfile.mkdtemp(prefix="throughput-run-"))
    try:
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "reconvla_ur5.cli", "run", "--episodes", "1", "--seed",
                               str(LOOP_SEED), "--quiet", "--out", str(out)], cwd=tree, env=env,
                              capture_output=True, text=True, timeout=600, check=False)
        process_s = time.perf_counter() - t0
        if done.returncode != 0:
            raise RuntimeError(f"run in {tree} exited {done.returncode}:\n{done.stderr[-2000:]}")
        steps_file = Path(glob.glob(str(out / "episodes" / "*" / "steps.jsonl"))[0])
        rows = [json.loads(line) for line in steps_file.read_text().splitlines()]
        episode = json.loads((out / "summary.json").read_text())["episodes"][0]
    finally:
        shutil.rmtree(out, ignore_errors=True)
    steps = [r["timings_ms"]["step"] for r in rows]
    return {"loop_ms": sum(steps), "step_ms": statistics.median(steps), "steps": len(rows),
            "process_s": process_s, "success": episode["success"], "end": episode["end_reason"],
            "parts": {p: statistics.median(r["timings_ms"].get(p, 0.0) for r in rows) for p in LOOP_PARTS}}


def section_loop(args) -> Section:
    trees, env = args.trees.get(), tree_env()
    runs = {side: [] for side in trees}
    for rnd in range(args.loop_rounds + 1):  # the first round warms the caches, unmeasured
        for side in (("baseline", "new") if rnd % 2 == 0 else ("new", "baseline")):
            r = run_episode(trees[side], env)
            if rnd:
                runs[side].append(r)
    ratio = statistics.median(n["loop_ms"] / b["loop_ms"] for n, b in zip(runs["new"], runs["baseline"]))
    med = {side: {k: statistics.median(r[k] for r in rs) for k in ("loop_ms", "step_ms", "process_s")}
           for side, rs in runs.items()}
    lines = [
        f"`reconvla-ur5 run --episodes 1 --seed {LOOP_SEED}` on the default cell (`configs/sim.toml`: the "
        "twin, the shipped compact policy, cqr, K = 10; sim clock) in the tree of "
        f"`{args.trees.rev}` (*baseline*, the code when issue #18 was filed) and in this working tree "
        f"(*new*), each a fresh process, alternated, {args.loop_rounds} rounds after one warm-up round. "
        "*loop*: the episode's steps' `timings_ms.step` summed (observe, decide, check, execute; "
        "start-up excluded); *new / baseline*: the median of the per-round ratios.", "",
        "| tree | loop s | **new / baseline** | median step ms | " + " | ".join(f"{p} ms" for p in LOOP_PARTS)
        + " | steps | outcome | process s |",
        "|---|---:|---:|---:|" + "---:|" * len(LOOP_PARTS) + "---:|---|---:|"]
    for side, rs in runs.items():
        parts = " | ".join(f"{statistics.median(r['parts'][p] for r in rs):.1f}" for p in LOOP_PARTS)
        ends = sorted({f"{'success' if r['success'] else 'failure'} ({r['end']})" for r in rs})
        lines.append(f"| {side} | {med[side]['loop_ms'] / 1e3:.2f} | {f'**{ratio:.2f}**' if side == 'new' else ''} "
                     f"| {med[side]['step_ms']:.1f} | {parts} | {'/'.join(str(s) for s in sorted({r['steps'] for r in rs}))} "
                     f"| {', '.join(ends)} | {med[side]['process_s']:.2f} |")
    lines.append("")
    return Section("The whole loop: one seeded episode, baseline and new", lines,
                   {"ratio": ratio, "med": med, "runs": runs,
                    "aim": ("whole-loop wall time of a seeded episode, new / baseline", ratio, "<=", AIM_LOOP)})


# ── twin: the controller per physics step, the servo stream vs bare mj_step ──


def section_twin(args) -> Section:
    import throughput_twin as tt

    opts = argparse.Namespace(seconds=args.twin_seconds, baseline_rev=args.trees.rev)
    runs = {"new": [], "baseline": []}
    for _ in range(args.twin_rounds):
        for impl in runs:
            runs[impl].append(tt._run_worker(impl, "controller", opts))
    cases = ("hold", "servoL 125 Hz, target held", "servoL 125 Hz")
    med = {impl: {c: tt._median_of(rs, "controller", "cases", c) for c in cases} for impl, rs in runs.items()}
    bare = {impl: tt._median_of(rs, "controller", "bare mj_step") for impl, rs in runs.items()}
    lines = [
        f"`bench/throughput_twin.py`'s controller workers (its page: `docs/bench-throughput-twin.md`), "
        f"{args.twin_rounds} alternated rounds of {args.twin_seconds:g} simulated s per case: the twin of "
        f"`{args.trees.rev}` (*baseline*) and the working tree's (*new*), the bench/twin.py scene, sim clock, "
        "servo rate 125 Hz, physics step 2 ms. *vs bare mj_step*: the case's speed over bare `mj_step`'s on "
        "the same twin's data, measured right before it.", "",
        "| case | code | µs / physics step | controller µs / step | **vs bare mj_step** (wall) | vs bare (CPU) |",
        "|---|---|---:|---:|---:|---:|"]
    for impl in runs:
        lines.append(f"| bare mj_step | {impl} | {bare[impl]['us_per_step']:.1f} | — | 1.00 | 1.00 |")
    for c in cases:
        for impl in runs:
            m = med[impl][c]
            lines.append(f"| {c} | {impl} | {m['us_per_step']:.1f} | {m['controller_us_per_step']:.1f} "
                         f"| **{m['vs_bare']:.2f}** | {m['vs_bare_cpu']:.2f} |")
    lines.append("")
    servo = med["new"]["servoL 125 Hz"]["vs_bare"]
    return Section("The twin: controller cost per physics step, servo stream vs bare mj_step", lines,
                   {"med": med, "aim": ("lock-step servoL stream's speed / bare mj_step's", servo, ">=", AIM_SERVO)})


# ── startup: launch → first step of `run`, baseline and new ─────────────


def section_startup(args) -> Section:
    from startup import time_run

    trees, env = args.trees.get(), tree_env()
    for tree in trees.values():  # bytecode and page caches
        time_run(tree, 1, env)
    rows = {side: [] for side in trees}
    for rnd in range(args.startup_runs):
        for side in (("baseline", "new") if rnd % 2 == 0 else ("new", "baseline")):
            r = time_run(trees[side], 3, env)
            r["before_step_s"] = r["first_step_s"] - r["step_s"]
            rows[side].append(r)
    cols = ("before_step_s", "first_step_s", "first_step_cpu_s", "step_s")
    med = {side: {c: statistics.median(r[c] for r in rs) for c in cols} for side, rs in rows.items()}
    ratio = med["new"]["before_step_s"] / med["baseline"]["before_step_s"]
    lines = [
        f"`bench/startup.py`'s measure (its page: `docs/bench-startup.md`): `reconvla-ur5 run --episodes 1 "
        f"--max-steps 3` on the default cell, {args.startup_runs} fresh processes per tree, alternated, after "
        "one warm-up each; medians in s. *launch → first step starts*: until the first `steps.jsonl` line "
        "less that step's own time.", "",
        "| tree | **launch → first step starts** | launch → first step recorded | CPU s by then | first step |",
        "|---|---:|---:|---:|---:|"]
    for side in rows:
        m = med[side]
        lines.append(f"| {side} | **{m['before_step_s']:.2f}** | {m['first_step_s']:.2f} | "
                     f"{m['first_step_cpu_s']:.2f} | {m['step_s']:.2f} |")
    lines += ["", f"new / baseline, launch → first step starts: **{ratio:.2f}**.", ""]
    return Section("Start-up: launch → first step of `run`, baseline and new", lines,
                   {"med": med, "aim": ("launch → first step, new / baseline", ratio, "<=", AIM_STARTUP)})


SECTIONS: dict[str, Callable[[argparse.Namespace], Section]] = {
    "policy": section_policy, "loop": section_loop, "twin": section_twin, "startup": section_startup}
DEFAULT_SECTIONS = tuple(SECTIONS)


def aims(summaries: dict[str, dict]) -> list[str]:
    """The issue's four aims, as this run measured them."""
    rows = []
    for name, summary in summaries.items():
        what, value, op, bound = summary["aim"]
        met = value <= bound if op == "<=" else value >= bound
        rows.append(f"| {what} | {name} | {value:.2f} | {op} {bound} | **{'met' if met else 'not met'}** |")
    return ["## Issue #18's aims in this run", "", "| ratio | section | measured | aim | |",
            "|---|---|---:|---|---|", *rows, ""]


def product_gflop(config, k: int) -> float:
    """GFLOP of the matrix products of one K-candidate call's Euler loop (2 per multiply-add),
    from the model's sizes: the time MLP, per layer q / kv / out of both attentions, the two
    attention products over the action tokens and over the prefix, and the MLP."""
    m, w, h = k * config.chunk_size, config.width, config.chunk_size
    prefix = len(config.cameras) * config.tokens_per_camera + config.max_words + 1
    per_layer = (m * w * w * 4 + m * w * 2 * w  # self: q, kv, out; cross: q, out
                 + 2 * m * h * w  # self-attention scores and values (each candidate's H tokens)
                 + 2 * m * prefix * w  # cross-attention to the prefix
                 + 2 * m * w * config.mlp_ratio * w)
    step = m * config.action_dim * w + m * 2 * w * w + m * w * w + config.expert_layers * per_layer \
        + m * w * config.action_dim
    return 2 * step * config.num_steps / 1e9


def matmul_gflops(m: int, k: int, n: int, repeats: int) -> float:
    """This core's float32 rate (GFLOP/s, one thread) for an (m × k) @ (k × n) product, best of
    ``repeats`` (each timed over enough products to last ~10 ms)."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    per = max(1, int(1e7 / (2 * m * k * n) * 100))  # ~10 ms at 100 GFLOP/s
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(per):
            torch.mm(a, b)
        best = min(best, (time.perf_counter() - t) / per)
    return 2 * m * k * n / best / 1e9


def meaning(summaries: dict[str, dict], config) -> list[str]:
    """The reading of the figures, from what the sections measured."""
    out = ["## What the figures mean", ""]
    pol, loop = summaries.get("policy"), summaries.get("loop")
    floor_ms = None
    if pol:
        r = pol["ratios"]
        worst = max(d for (name, _), pair in pol["diff"].items() if name == "onnx" for d in pair[1:])
        out.append(
            "- **The policy**: ONNX Runtime samples at "
            + ", ".join(f"{r['onnx'][k]:.2f}× the eager call at K = {k}" for k in sorted(r["onnx"]))
            + "; the traced graphs at " + ", ".join(f"{r['traced'][k]:.2f}×" for k in sorted(r["traced"]))
            + f". The ONNX path's z_a stays within {worst:.1e} of the eager model's (the issue's bound: 1e-5); "
            "it runs ORT's basic graph optimisations only (the extended and full levels' fused layer-norm / "
            "attention kernels drifted up to 1.7e-5 over the ten Euler steps, at no gain in speed), on graphs "
            "exported at opset 20, whose Gelu is one operator (opset 17 spelt it in five). Both fast paths remove "
            "per-operation overhead (Python, dispatch, the per-step time embedding, the K-fold expanded "
            "prefix); what is left is the arithmetic.")
        if AIM_K in r["onnx"]:
            gflop = product_gflop(config, AIM_K)
            rows = AIM_K * config.chunk_size
            peak = matmul_gflops(1024, 1024, 1024, 5)
            rate = matmul_gflops(rows, config.width, config.mlp_ratio * config.width, 20)
            floor_ms = gflop / rate * 1e3
            out.append(
                f"- **The arithmetic floor**: a K = {AIM_K} call's products are {gflop:.2f} GFLOP (from the "
                f"model's sizes: `product_gflop`). On one thread this core multiplies float32 at {rate:.0f} "
                f"GFLOP/s in the model's largest product ({rows} × {config.width} × "
                f"{config.mlp_ratio * config.width}, the MLP's; {peak:.0f} GFLOP/s in a 1024³ one), both "
                f"measured in this run: the products alone take {floor_ms:.1f} ms at that rate. The ONNX path "
                f"takes {pol['ms'][('onnx', AIM_K)]:.1f} ms ({pol['ms'][('onnx', AIM_K)] / floor_ms:.1f}× the "
                f"floor), the eager one {pol['ms'][('eager', AIM_K)]:.1f} ms.")
    if loop:
        new, base = loop["med"]["new"], loop["med"]["baseline"]
        parts = {p: statistics.median(r["parts"][p] for r in loop["runs"]["new"]) for p in LOOP_PARTS}
        line = (f"- **The whole loop**: a seeded episode's loop takes {loop['ratio']:.2f}× the baseline's "
                f"(median step {new['step_ms']:.1f} vs {base['step_ms']:.1f} ms). Of the new step, the policy "
                f"is {parts['policy_total']:.1f} ms, observing (two 128² renders) {parts['observe']:.1f} ms, "
                f"the servo stream {parts['servo']:.1f} ms.")
        if floor_ms is not None:
            best = new["step_ms"] - parts["policy_total"] + floor_ms
            reach = best / base["step_ms"]
            line += (f" A policy doing nothing but its products at that rate ({floor_ms:.1f} ms), everything "
                     f"else as now, would give a {best:.1f} ms step, {reach:.2f}× the baseline's")
            line += (f": even that misses the ≤ {AIM_LOOP}× aim. " if reach > AIM_LOOP else
                     f", just inside the ≤ {AIM_LOOP}× aim: reaching it needs the policy at its arithmetic "
                     "floor, with no time left for attention, norms, GELU or the prefix. ")
            line += ("Below that lie less arithmetic per decision (fewer Euler steps or candidates, a smaller "
                     "model, lower precision) or other frames (the renders; the policy was trained on "
                     "these): changes of behaviour the issue rules out.")
        out.append(line)
    twin = summaries.get("twin")
    if twin:
        m = twin["med"]["new"]
        out.append(
            f"- **The twin**: the servoL stream runs at {m['servoL 125 Hz']['vs_bare']:.2f}× bare `mj_step` "
            f"(baseline {twin['med']['baseline']['servoL 125 Hz']['vs_bare']:.2f}×); with the target held "
            f"(the per-step controller alone) {m['servoL 125 Hz, target held']['vs_bare']:.2f}×. What is left "
            "is the interpreter: per servo period the servoL call (argument checks, the warm-started IK, the "
            "filter's retarget) and per physics step the gripper's force loop and the contact check, each a "
            "few dozen µs of Python beside a ~40 µs `mj_step` (`docs/bench-throughput-twin.md`). Reaching "
            f"{AIM_SERVO}× takes that code out of the interpreter (compiled, as a MuJoCo control callback).")
    st = summaries.get("startup")
    if st:
        m = st["med"]
        out.append(
            f"- **Start-up**: launch → first step {m['new']['before_step_s']:.2f} s against "
            f"{m['baseline']['before_step_s']:.2f} s ({st['aim'][1]:.2f}×). A `run` on the twin no "
            "longer imports torch (1.5–2 s here: the CUDA build's libraries): the policy samples through "
            "ONNX Runtime (its sessions load in ~0.2 s where the traced path traced for ~0.8 s), CQR "
            "scores with a numpy forward pass, and the candidates' noise comes from `SeededNoise` "
            "(torch's CPU stream in numpy); nor `scipy` (`scipy.stats`, `scipy.spatial`, `scipy.linalg`: "
            "rotations and the SMD solve in numpy).")
    return out + [""]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sections", default=",".join(DEFAULT_SECTIONS),
                   help=f"comma-separated, from {', '.join(SECTIONS)} (default: all)")
    p.add_argument("--rounds", type=int, default=21, help="timed rounds of the policy section (each path once per K)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--ks", type=int, nargs="+", default=list(KS))
    p.add_argument("--loop-rounds", type=int, default=3, help="episodes per tree in the loop section")
    p.add_argument("--twin-rounds", type=int, default=3, help="worker rounds per twin in the twin section")
    p.add_argument("--twin-seconds", type=float, default=2.0, help="simulated seconds per twin case")
    p.add_argument("--startup-runs", type=int, default=5, help="fresh processes per tree")
    p.add_argument("--baseline-rev", default=BASELINE_REV, help="the revision to compare with (loop, twin, startup)")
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
    if min(args.loop_rounds, args.twin_rounds, args.startup_runs) < 1 or args.twin_seconds <= 0:
        p.error("--loop-rounds, --twin-rounds, --startup-runs and --twin-seconds must be positive")
    args.checkpoint = args.checkpoint.resolve()
    args.trees = Trees(args.baseline_rev)
    torch.set_num_threads(1)
    started = datetime.datetime.now(datetime.timezone.utc)
    load0, t0 = os.getloadavg(), time.perf_counter()
    sections = []
    try:
        for name in names:
            print(f"section {name} ...", flush=True)
            sections.append(SECTIONS[name](args))
    finally:
        args.trees.close()
    summaries = {name: sec.summary for name, sec in zip(names, sections, strict=True)}
    load1 = os.getloadavg()
    cmd = " ".join(["bench/throughput.py", *(argv if argv is not None else sys.argv[1:])])
    import onnxruntime

    lines = [
        "# Throughput: the loop and its parts, baseline and new side by side (issue #18)", "",
        f"`{cmd}`, {started:%Y-%m-%d %H:%M} UTC; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__}, ONNX Runtime {onnxruntime.__version__}, one "
        f"thread each; load average "
        f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} (1 / 5 / 15 min) at the start, "
        f"{load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f} at the end (other jobs share this "
        f"machine: absolute times move with them, the side-by-side ratios much less); "
        f"{time.perf_counter() - t0:.0f} s in all. Baseline: `{args.baseline_rev}`.", "",
        *aims(summaries)]
    for s in sections:
        lines += [f"## {s.title}", "", *s.lines]
    lines += meaning(summaries, CompactFlowPolicy.from_checkpoint(args.checkpoint, fast=False).config)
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
