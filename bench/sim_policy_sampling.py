"""K = 10 shared-prefix sampling of two compact-policy checkpoints, side by side on one thread.

    git worktree add ../old-checkout 4f7712c   # e.g. the first compact policy, as a baseline
    .venv/bin/python bench/sim_policy_sampling.py --baseline ../old-checkout/checkpoints/sim \
        --baseline-label "checkpoints/sim at 4f7712c" --candidate checkpoints/sim

The two are called alternately (ABAB...) on the same observations (twin frames of one
scene), so machine load hits them alike; writes the medians and their ratio to
``docs/bench-sim-policy-sampling.md``. The issue's budget: the candidate costs at most 1.5x
the baseline.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from reconvla_ur5.policy.compact import CompactFlowPolicy  # noqa: E402
from reconvla_ur5.policy.protocol import Observation  # noqa: E402
from reconvla_ur5.control.config import load_config  # noqa: E402
from reconvla_ur5.envs.task_env import TaskEnv  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", type=Path, required=True)
    p.add_argument("--baseline-label", help="how the report names the baseline (default: its path)")
    p.add_argument("--candidate", type=Path, default=REPO / "checkpoints" / "sim")
    p.add_argument("--repeats", type=int, default=41)
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--out", type=Path, default=REPO / "docs" / "bench-sim-policy-sampling.md")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = TaskEnv(load_config())
    obs = env.reset("wipes_near_red_cup", "standard", 1000)
    observation = Observation(obs.images, obs.state, env.instruction)
    env.close()
    policies = {"baseline": CompactFlowPolicy.from_checkpoint(args.baseline),
                "candidate": CompactFlowPolicy.from_checkpoint(args.candidate)}
    times: dict[str, list[float]] = {n: [] for n in policies}
    load0 = os.getloadavg()[0]
    for i in range(args.repeats + 2):
        for name, pol in policies.items():
            gen = torch.Generator().manual_seed(i)
            t = time.perf_counter()
            pol.sample(observation, args.k, gen)
            if i >= 2:  # two warm-ups
                times[name].append(time.perf_counter() - t)
    med = {n: statistics.median(v) * 1e3 for n, v in times.items()}
    ratio = med["candidate"] / med["baseline"]
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    labels = {"baseline": args.baseline_label or f"`{os.path.relpath(args.baseline.resolve(), REPO)}`",
              "candidate": f"`{os.path.relpath(args.candidate.resolve(), REPO)}`"}
    text = (f"# K = {args.k} sampling: candidate vs baseline compact checkpoint\n\n"
            f"`bench/sim_policy_sampling.py`, {stamp}; {platform.machine()}, {os.cpu_count()} cores, "
            f"torch {torch.__version__}, 1 thread; 1-min load average {load0:.1f} at the start, "
            f"{os.getloadavg()[0]:.1f} at the end; median of {args.repeats} alternating calls after 2 warm-ups, "
            f"one twin observation (two 128² frames).\n\n"
            f"| checkpoint | folder | parameters | median ms |\n|---|---|---:|---:|\n"
            + "".join(f"| {n} | {labels[n]} | {sum(x.numel() for x in policies[n].model.parameters())} | "
                      f"{med[n]:.1f} |\n" for n in ("baseline", "candidate"))
            + f"\nRatio candidate / baseline = **{ratio:.2f}** (budget 1.5).\n")
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
