"""Benchmark of the reliability layer on one CPU core; writes docs/bench-reliability.md.

Per decision: build the CQR input of K = 10 candidates (latent width L = 1024, π0's) with
``features``, score them with ``CQR.score``, choose with ``select(..., "cqr")`` and compute
one SMD distance of the 8-D state — the work the control loop adds to each policy step.
Also the time to fit the CQR on 100k × 1031 rows with the default settings (one thread;
``--fit-threads 1 2`` adds a two-thread fit side by side).

    .venv/bin/python bench/reliability.py [--reps 5000] [--fit-rows 100000]
                                          [--fit-threads 1 [2]] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from reconvla_ur5.conventions import ACTION_DIM, STATE_DIM
from reconvla_ur5.reliability import CQR, SMD, features, select, smd_threshold_quantile
from reconvla_ur5.reliability.synthetic import heteroscedastic_data
from reconvla_ur5.files import write_text_atomic

K, L = 10, 1024


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _stats_us(samples_s: list[float]) -> tuple[float, float, float]:
    us = np.array(samples_s) * 1e6
    return float(np.median(us)), float(np.percentile(us, 99)), float(us.mean())


def _time(fn, reps: int) -> list[float]:
    for _ in range(min(200, reps)):  # warm-up
        fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reps", type=int, default=5000)
    p.add_argument("--fit-rows", type=int, default=100_000)
    p.add_argument("--fit-threads", type=int, nargs="+", default=[1])
    p.add_argument("--out", type=Path,
                   default=Path(__file__).resolve().parents[1] / "docs" / "bench-reliability.md")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    load_before = os.getloadavg()

    x, d = heteroscedastic_data(args.fit_rows, L + ACTION_DIM, rng)
    fits = {}
    for threads in args.fit_threads:
        cqr = CQR(num_threads=threads)
        t0 = time.perf_counter()
        cqr.fit(x, d)
        fits[threads] = (time.perf_counter() - t0, cqr.history["epochs_run"],
                         cqr.history["best_epoch"])
    del x, d
    x_cal, d_cal = heteroscedastic_data(2000, L + ACTION_DIM, rng)
    cqr.calibrate(x_cal, d_cal)

    expert = rng.standard_normal((5000, STATE_DIM))
    smd = SMD.fit(expert)
    smd.threshold = smd_threshold_quantile(smd.score(rng.standard_normal((2000, STATE_DIM))))

    latents = rng.standard_normal((K, L)).astype(np.float32)
    actions = rng.normal(0, 0.01, (K, 1, ACTION_DIM))  # (K, H=1, 7) chunks at the executed step
    state = rng.standard_normal(STATE_DIM)
    feats = features(latents, actions[:, 0])
    scores = cqr.score(feats)

    def decision():
        s = cqr.score(features(latents, actions[:, 0]))
        select(actions, s, "cqr")
        return smd.distance(state) > smd.threshold

    rows = {
        "features (concat z_a, â)": _time(lambda: features(latents, actions[:, 0]), args.reps),
        "CQR.score, K=10": _time(lambda: cqr.score(feats), args.reps),
        "select(cqr)": _time(lambda: select(actions, scores, "cqr"), args.reps),
        "SMD.distance, one state": _time(lambda: smd.distance(state), args.reps),
        "whole decision (all of the above)": _time(decision, args.reps),
    }
    load_after = os.getloadavg()

    lines = [
        "# Benchmark: reliability layer (CQR scoring, selection, SMD)",
        "",
        f"Produced by `.venv/bin/python bench/reliability.py` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "",
        f"Machine: {_cpu_model()}, {os.cpu_count()} logical cores (shared with other jobs: load "
        f"average {load_before[0]:.2f} before, {load_after[0]:.2f} after), Python "
        f"{platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}. "
        f"`torch.set_num_threads(1)` for the per-decision path.",
        "",
        f"## Per decision (K = {K} candidates, L = {L}, features {L + ACTION_DIM}; {args.reps} repetitions "
        f"after 200 warm-up calls)",
        "",
        "CQR model: default settings, MLP 1031 → 128 → 128 → 1 (ReLU), standardisation as "
        "buffers inside the model, `torch.inference_mode`.",
        "",
        "| step | median µs | p99 µs | mean µs |",
        "|---|---:|---:|---:|",
    ]
    for name, samples in rows.items():
        med, p99, mean = _stats_us(samples)
        lines.append(f"| {name} | {med:.1f} | {p99:.1f} | {mean:.1f} |")
    total_med = statistics.median(rows["whole decision (all of the above)"]) * 1e3
    lines += [
        "",
        f"Whole decision: median {total_med:.3f} ms (aim: well under 1 ms).",
    ]
    if max(load_before[0], load_after[0]) > (os.cpu_count() or 1):
        lines += [
            "",
            "The load average exceeded the core count during this run, so this process was "
            "time-sliced with other jobs: p99 and mean then measure preemption (scheduler "
            "slices of milliseconds), not the code; the median is the cost of the work. On a "
            "robot PC give the control loop a core of its own.",
        ]
    lines += [
        "",
        f"## CQR fit, {args.fit_rows} × {L + ACTION_DIM} rows (synthetic heteroscedastic data), default "
        "settings",
        "",
        "Adam, batch 512, lr 1e-3, 10 % held out for early stopping (patience 3, at most 20 "
        "epochs).",
        "",
        "| torch threads | fit seconds | epochs run | best epoch |",
        "|---:|---:|---:|---:|",
    ]
    for threads, (secs, epochs, best) in fits.items():
        lines.append(f"| {threads} | {secs:.1f} | {epochs} | {best} |")
    lines.append("")
    if 1 in fits and 2 in fits:
        lines += [f"Side by side in this run, two threads took {fits[2][0] / fits[1][0]:.2f}× "
                  "the one-thread time (`num_threads=1` is the default).", ""]
    secs, epochs, _ = next(iter(fits.values()))
    lines += ["Fit time scales with the epochs early stopping allows; the cap of 20 epochs "
              f"would take ≈ {secs / epochs * 20:.0f} s at this run's pace.", ""]
    write_text_atomic(args.out, "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
