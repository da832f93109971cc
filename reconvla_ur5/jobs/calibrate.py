"""``reconvla-ur5 calibrate {cqr,smd}``: the reliability layer's calibration for one cell.

Defaults are the sim cell's: the policy in ``checkpoints/sim``, artifacts to
``calibration/sim/{cqr,smd}``; the demonstration set is always named (``--dataset``). See
``docs/calibration-guide.md`` for the recipe and the exact commands behind the shipped
artifacts.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from reconvla_ur5.calibration import cqr as cqr_cal
from reconvla_ur5.calibration import smd as smd_cal
from reconvla_ur5.files import sha256_file
from reconvla_ur5.policy.checkpoint import load_checkpoint
from reconvla_ur5.reliability.cqr import VARIANTS
from reconvla_ur5.reliability.smd import DEFAULT_YOUDEN_TAUS

DEFAULT_POLICY = Path("checkpoints/sim")
DEFAULT_CQR_OUT = Path("calibration/sim/cqr")
DEFAULT_SMD_OUT = Path("calibration/sim/smd")


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers; got {text!r}") from None


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers; got {text!r}") from None


MAX_GRID = 100_000  # levels of a --taus grid (the default has 101)


def _grid(text: str) -> np.ndarray:
    """``start:stop:step`` (stop included) or a comma list of levels."""
    if ":" in text:
        try:
            start, stop, step = (float(v) for v in text.split(":"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected start:stop:step; got {text!r}") from None
        if step <= 0 or stop < start:
            raise argparse.ArgumentTypeError(f"need step > 0 and stop >= start; got {text!r}")
        if not (stop - start) / step <= MAX_GRID:  # 0:1:1e-12 would ask numpy for 8 TB (nan: False too)
            raise argparse.ArgumentTypeError(f"at most {MAX_GRID} levels; got {text!r}")
        return np.round(np.arange(start, stop + step / 2, step), 9)
    return np.asarray(_floats(text))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reconvla-ur5 calibrate",
                                description="Calibrate the reliability layer of one cell.")
    sub = p.add_subparsers(dest="what", required=True)

    c = sub.add_parser("cqr", help="D_τ → quantile model → conformal offset → coverage report",
                       description="Build D_τ (the policy on demonstration observations with "
                       "--seeds noise draws each), split it by episode into train/calibration/"
                       "test, fit the quantile model, calibrate the offset and write the "
                       "artifact with a coverage report on the test split.")
    c.add_argument("--dataset", type=Path,
                   help="LeRobotDataset v3 demonstration folder (required with --collect open-loop)")
    c.add_argument("--policy", type=Path, default=DEFAULT_POLICY,
                   help=f"policy checkpoint folder: compact sim policy or π0 "
                   f"(default {DEFAULT_POLICY})")
    c.add_argument("--out", type=Path, default=DEFAULT_CQR_OUT,
                   help=f"artifact folder, replaced atomically (default {DEFAULT_CQR_OUT})")
    c.add_argument("--seeds", type=int, default=20,
                   help="noise draws per demonstration frame (default 20, as the paper)")
    c.add_argument("--alpha", type=float, default=0.1,
                   help="miscoverage of the conformal bound (default 0.1 → 90%% coverage)")
    c.add_argument("--tau", type=_floats, default=None,
                   help="quantile level(s) to train, comma-separated (default 0.9 for dis/cos; "
                   "alpha/2,1-alpha/2 for piw); the largest scores")
    c.add_argument("--variant", choices=VARIANTS, default="dis",
                   help="error target: dis = ||â[:6]−a_gt[:6]||₂ (default), cos = 1 − cosine, "
                   "piw = per-dimension residual box")
    c.add_argument("--split", type=_floats, default=list(cqr_cal.DEFAULT_SPLIT),
                   help="shares of episodes for train,calibration,test (default 0.6,0.2,0.2)")
    c.add_argument("--seed", type=int, default=0,
                   help="seeds the noise draws, the episode split and the model fit (default 0)")
    c.add_argument("--stride", type=int, default=1,
                   help="use every STRIDE-th frame of each episode (default 1: all)")
    c.add_argument("--max-episodes", type=int, default=None,
                   help="use only the first N episodes of the dataset (default: all)")
    c.add_argument("--hidden", type=_ints, default=[128, 128],
                   help="hidden widths of the quantile MLP (default 128,128)")
    c.add_argument("--epochs", type=int, default=30, help="max training epochs (default 30)")
    c.add_argument("--val-fraction", type=float, default=0.1,
                   help="share of the training episodes held out for early stopping "
                   "(default 0.1)")
    c.add_argument("--closed-loop", action="store_true",
                   help="collect D_τ closed-loop on the twin (the policy acting, the scripted "
                   "expert labelling the visited states) instead of on the demonstrations; "
                   "--dataset is then unused")
    c.add_argument("--tasks", default="all",
                   help="closed-loop: comma-separated task names, or all demonstrated tasks "
                   "(default all)")
    c.add_argument("--condition", default="standard",
                   help="closed-loop: the scene condition (default standard)")
    c.add_argument("--episodes", type=int, default=2,
                   help="closed-loop: seeded scenes per task, each rolled out --seeds times "
                   "(default 2)")
    c.add_argument("--layout-seed", type=int, default=1000,
                   help="closed-loop: first scene seed (default 1000, away from the "
                   "demonstrations' 0, 1, …)")
    c.add_argument("--max-steps", type=int, default=None,
                   help="closed-loop: decisions per rollout at most (default: the task's)")
    c.add_argument("--quiet", action="store_true", help="no progress display")
    c.add_argument("--force", action="store_true",
                   help="replace an artifact in --out even if it was built for another "
                   "latent width")

    s = sub.add_parser("smd", help="μ, Σ from expert states → threshold (γ-quantile or Youden)",
                       description="Fit the state Mahalanobis statistics on the demonstration "
                       "set's observation.state and choose the halt threshold.")
    s.add_argument("--dataset", type=Path, nargs="+", required=True,
                   help="LeRobotDataset v3 demonstration folder(s), read as one set")
    s.add_argument("--out", type=Path, default=DEFAULT_SMD_OUT,
                   help=f"artifact folder, replaced atomically (default {DEFAULT_SMD_OUT})")
    s.add_argument("--method", choices=("quantile", "youden"), default="quantile",
                   help="threshold rule (default quantile); youden needs --campaign")
    s.add_argument("--gamma", type=float, default=0.99,
                   help="quantile level of calibration distances (default 0.99)")
    s.add_argument("--unit", choices=smd_cal.UNITS, default="state",
                   help="quantile method: over every calibration state's distance (state, "
                   "default, the paper's) or over each calibration episode's maximum (episode: "
                   "≈ 1 − γ of nominal episodes halted)")
    s.add_argument("--holdout", type=float, default=0.2,
                   help="without --campaign: share of demonstration episodes held out as the "
                   "calibration states (default 0.2); μ, Σ come from the rest")
    s.add_argument("--calibration-dataset", type=Path, default=None, metavar="DIR",
                   help="quantile method: calibration states from this other demonstration set "
                   "(e.g. one recorded with other seeds); μ, Σ then come from all of --dataset")
    s.add_argument("--campaign", type=Path, nargs="+", default=None, metavar="DIR",
                   help="labelled calibration campaign folder(s), each a `reconvla-ur5 run --out "
                   "DIR` folder; μ, Σ then come from all demonstration states")
    s.add_argument("--campaign-distances", choices=smd_cal.DISTANCE_SOURCES,
                   default="recompute",
                   help="recompute (default): distances of the reported robot states under the "
                   "μ, Σ fitted here; recorded: the smd values the loop recorded (only valid if "
                   "the campaign ran with these same statistics)")
    s.add_argument("--youden-alpha", type=float, default=2.0,
                   help="weight of false halts in J = TPR − α·FPR (default 2)")
    s.add_argument("--taus", type=_grid, default=DEFAULT_YOUDEN_TAUS,
                   help="Youden grid of quantile levels, start:stop:step or a list "
                   "(default 0.5:1.0:0.005)")
    s.add_argument("--ridge", type=float, default=1e-6,
                   help="λ added to Σ's diagonal (default 1e-6)")
    s.add_argument("--seed", type=int, default=0, help="seeds the held-out split (default 0)")
    return p


def _command_line(argv: list[str]) -> str:
    return "reconvla-ur5 calibrate " + shlex.join(argv)


def _collect_open_loop(args, policy):
    from reconvla_ur5.policy.dataset import load_demos

    cameras, size = cqr_cal.policy_inputs(policy)
    size = size or cqr_cal.native_image_size(args.dataset, cameras[0])
    demos = load_demos(args.dataset, size, cameras)
    steps = cqr_cal.demo_steps(demos, cameras, args.stride, args.max_episodes)
    if not args.quiet:
        from tqdm import tqdm

        total = cqr_cal.selected_rows(demos, args.stride, args.max_episodes).size
        steps = tqdm(steps, total=total, desc="D_τ (frames)", unit="frame", file=sys.stderr,
                     mininterval=5)
    d_tau = cqr_cal.build_d_tau(policy, steps, n_seeds=args.seeds, seed=args.seed)
    return d_tau, {"collection": "open-loop on the demonstration observations",
                   "dataset": str(args.dataset), "stride": args.stride,
                   "a_gt": "the demonstration's recorded action at that frame"}


def _collect_closed_loop(args, policy):
    from reconvla_ur5.calibration.closed_loop import collect_closed_loop
    from reconvla_ur5.envs.tasks import demonstrated_task_names

    tasks = demonstrated_task_names() if args.tasks == "all" else \
        [t.strip() for t in args.tasks.split(",") if t.strip()]
    d_tau, rollouts = collect_closed_loop(policy, tasks, args.condition, args.episodes,
                                          args.seeds, layout_seed=args.layout_seed,
                                          seed=args.seed, max_steps=args.max_steps)
    ok = sum(r["success"] for r in rollouts)
    return d_tau, {"collection": f"closed-loop on the twin ({len(rollouts)} rollouts, "
                                 f"{ok} successful; condition {args.condition})",
                   "tasks": tasks, "rollouts": rollouts,
                   "a_gt": "the scripted expert's action at the state the policy reached"}


def run_cqr(args, argv: list[str]) -> int:
    if args.stride < 1 or (args.max_episodes is not None and args.max_episodes < 1):
        raise ValueError("--stride and --max-episodes must be positive integers")
    if not args.closed_loop and args.dataset is None:
        raise ValueError("--dataset: required with the open-loop collection (the demonstration set to read)")
    torch.set_num_threads(1)
    policy = load_checkpoint(args.policy)
    if not args.force:
        cqr_cal.check_width_against(args.out, policy.latent_dim)
    t0 = time.perf_counter()
    d_tau, source = (_collect_closed_loop if args.closed_loop else _collect_open_loop)(args,
                                                                                     policy)
    t2 = time.perf_counter()
    model, splits, per_split = cqr_cal.fit_and_calibrate(
        d_tau, variant=args.variant, taus=args.tau, alpha=args.alpha, split=args.split,
        seed=args.seed, cqr_options={"hidden": args.hidden, "max_epochs": args.epochs,
                                        "val_fraction": args.val_fraction})
    t3 = time.perf_counter()
    report = {
        "command": _command_line(argv),
        "collection": source.pop("collection"),
        "source": source,
        "policy": {"path": str(args.policy), "latent_dim": int(policy.latent_dim),
                   "chunk_size": int(policy.chunk_size),
                   "weights_sha256": sha256_file(args.policy / "model.safetensors")},
        "d_tau": {"rows": d_tau.n, "seeds": args.seeds, "latent_dim": d_tau.latent_dim,
                  "episodes": int(np.unique(d_tau.episodes).size),
                  "observations": int(np.unique(d_tau.observations).size),
                  "a_hat": "first (executed) action of each sampled chunk",
                  "a_gt": source["a_gt"]},
        "model": {"variant": model.variant, "taus": list(model.taus),
                  "score_tau": model.score_tau, "alpha": model.alpha, "offset": model.offset,
                  "n_cal": model.n_cal, "feature_width": model.feature_width,
                  "hidden": list(model.hidden), "target_dims": model.target_dims,
                  "history": model.history},
        "split_fractions": list(args.split),
        "split_episodes": {name: np.unique(d_tau.episodes[idx]).tolist()
                           for name, idx in splits.items()},
        "splits": per_split,
        "timings_s": {"collect_d_tau": t2 - t0, "fit_calibrate": t3 - t2},
    }
    cqr_cal.write_artifact(args.out, model, report)
    test = per_split["test"]
    lo, hi = test["coverage_wilson95"]
    print(f"wrote {args.out}: offset q = {model.offset:.6g}; test coverage "
          f"{test['coverage']:.3f} (Wilson 95% [{lo:.3f}, {hi:.3f}], {test['rows']} rows of "
          f"{test['episodes']} episodes; target {1 - args.alpha:.2f}); mean bound "
          f"{test['mean_bound']:.4g}")
    return 0


def run_smd(args, argv: list[str]) -> int:
    from reconvla_ur5.policy.dataset import concat_demos, load_demos

    if args.method == "youden" and args.campaign is None:
        raise ValueError("--method youden needs --campaign DIR (a labelled calibration "
                         "campaign: summary.json + recorded episodes)")
    if args.campaign is not None and args.calibration_dataset is not None:
        raise ValueError("give --campaign or --calibration-dataset, not both")
    campaign = (smd_cal.read_campaigns(args.campaign, args.campaign_distances)
                if args.campaign is not None else None)
    demos = concat_demos([load_demos(d, 1, cameras=()) for d in args.dataset])  # states only: no video decoded
    states, episodes = demos.state.astype(np.float64), demos.episode_index
    if campaign is None and args.calibration_dataset is None:
        cal = smd_cal.fit_holdout_quantile(states, episodes, gamma=args.gamma,
                                           holdout=args.holdout, ridge=args.ridge,
                                           seed=args.seed, unit=args.unit)
        fit_mask = np.isin(episodes, cal.info["fit_episodes"])
        held = [cal.smd.score(states[episodes == e]) for e in cal.info["calibration_episodes"]]
        cal_label = "held-out demonstration episodes"
    elif campaign is None:
        other = load_demos(args.calibration_dataset, 1, cameras=())
        other_eps = np.unique(other.episode_index)
        per_ep = [other.state[other.episode_index == e].astype(np.float64) for e in other_eps]
        cal = smd_cal.fit_quantile(states, per_ep, gamma=args.gamma, ridge=args.ridge,
                                   unit=args.unit, info={
                                       "calibration": f"demonstration set "
                                                      f"{args.calibration_dataset}"})
        fit_mask = np.ones(len(states), dtype=bool)
        held = [cal.smd.score(p) for p in per_ep]
        cal_label = "calibration-set episodes"
    if campaign is None:
        fit_eps = [cal.smd.score(states[(episodes == e) & fit_mask])
                   for e in np.unique(episodes[fit_mask])]
        dist = {"fit (expert)": np.concatenate(fit_eps), f"calibration ({cal_label})":
                np.concatenate(held)}
        would_halt = {cal_label: smd_cal.halt_share(held, cal.smd.threshold),
                      "fit demonstration episodes": smd_cal.halt_share(fit_eps,
                                                                       cal.smd.threshold)}
    else:
        cal = smd_cal.fit_campaign(states, campaign, method=args.method, gamma=args.gamma,
                                   youden_alpha=args.youden_alpha, taus=args.taus,
                                   ridge=args.ridge, unit=args.unit)
        fit_mask = np.ones(len(states), dtype=bool)
        per_episode = campaign.distances(cal.smd)
        dist = {"fit (expert)": cal.smd.score(states),
                "campaign (all)": np.concatenate(per_episode)}
        for label, sel in (("campaign successes", ~campaign.failed),
                           ("campaign failures", campaign.failed)):
            if sel.any():
                dist[label] = np.concatenate([d for d, f in zip(per_episode, sel) if f])
        would_halt = {f"campaign {'failures' if want else 'successes'}": smd_cal.halt_share(
            [d for d, f in zip(per_episode, campaign.failed) if f == want], cal.smd.threshold)
            for want in (False, True)}
    report = {
        "command": _command_line(argv), "dataset": [str(d) for d in args.dataset],
        "state": ("[x, y, z, qx, qy, qz, qw, grip] (m; unit quaternion, sign fixed as in "
                  "conventions.py; grip in [0, 1])"),
        "n_fit": cal.smd.n_fit, "fit_episodes": int(np.unique(episodes[fit_mask]).size),
        "ridge": cal.smd.ridge, "threshold": cal.smd.threshold, "threshold_info": cal.info,
        "distances": {k: smd_cal.distance_summary(v) for k, v in dist.items()},
        "would_halt": would_halt,
    }
    smd_cal.write_artifact(args.out, cal, report, args.youden_alpha)
    print(f"wrote {args.out}: t_s = {cal.smd.threshold:.6g} ({cal.info['method']}), "
          f"μ/Σ from {cal.smd.n_fit} expert states")
    return 0


def main(argv: list[str]) -> int:
    """Entry point of ``reconvla-ur5 calibrate``; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        return (run_cqr if args.what == "cqr" else run_smd)(args, argv)
    except (ValueError, OSError) as exc:  # OSError: FileNotFoundError, a name too long
        print(f"reconvla-ur5 calibrate {args.what}: error: {exc}", file=sys.stderr)
        return 2

