"""``reconvla-ur5 train-policy``: train the compact sim policy on recorded demonstrations
(:mod:`reconvla_ur5.policy.train`).
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

from reconvla_ur5.policy.train import TrainSettings, train


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="reconvla-ur5 train-policy", description=__doc__.splitlines()[0])
    D = TrainSettings  # the defaults are the settings' own
    p.add_argument("--dataset", required=True, type=Path, nargs="+",
                   help="LeRobotDataset v3 folder(s); several are trained on as one set")
    p.add_argument("--out", required=True, type=Path, help="checkpoint folder to write")
    p.add_argument("--ema", type=float, default=D.ema,
                   help="decay of the exponential moving average of the weights that is saved (0: none)")
    p.add_argument("--checkpoint-every", type=int, default=D.checkpoint_every,
                   help="also write OUT/step-NNNNNN (and the resume state) every N steps (0: only at the end)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in OUT from its last resume state (same arguments)")
    p.add_argument("--seed", type=int, default=D.seed, help="seeds init, batches, noise, split")
    p.add_argument("--steps", type=int, default=D.steps, help="optimiser steps")
    p.add_argument("--batch-size", type=int, default=D.batch_size, help="frames per step")
    p.add_argument("--flow-samples", type=int, default=D.flow_samples,
                   help="(noise, t) draws per frame per step; the prefix is encoded once")
    p.add_argument("--lr", type=float, default=D.lr, help="peak AdamW learning rate")
    p.add_argument("--warmup-steps", type=int, default=D.warmup_steps)
    p.add_argument("--holdout", type=float, default=D.holdout, help="fraction of episodes held out")
    p.add_argument("--val-every", type=int, default=D.val_every, help="held-out loss every N steps")
    p.add_argument("--eval-frames", type=int, default=D.eval_frames, help="held-out frames for eval.json")
    p.add_argument("--eval-k", type=int, default=D.eval_k, help="candidates per frame in eval.json")
    p.add_argument("--threads", type=int, default=D.threads, help="torch threads (1 on shared 2-core hosts)")
    p.add_argument("--shift-px", type=int, default=D.shift_px,
                   help="random image shift augmentation, pixels at encoder size (default size/16)")
    p.add_argument("--image-size", type=int, default=D.image_size)
    p.add_argument("--width", type=int, default=D.width)
    p.add_argument("--expert-layers", type=int, default=D.expert_layers)
    p.add_argument("--chunk-size", type=int, default=D.chunk_size)
    args = p.parse_args(argv)
    for name in ("steps", "batch_size", "flow_samples", "val_every", "eval_k", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0.0 <= args.ema < 1.0:
        p.error(f"--ema must be in [0, 1), got {args.ema}")
    if args.checkpoint_every < 0:
        p.error(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    return args


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    fields = {f.name for f in dataclasses.fields(TrainSettings)} - {"command", "dataset"}
    settings = TrainSettings(**{k: v for k, v in vars(args).items() if k in fields}, dataset=tuple(args.dataset),
                             command="reconvla-ur5 train-policy " + shlex.join(argv))
    try:
        summary = train(settings)
    except (FileNotFoundError, ValueError) as err:
        print(f"train-policy: {err}", file=sys.stderr)
        return 2
    ev = summary["eval"]["executed_action"]
    print(f"train-policy: wrote {args.out} ({summary['parameters']} parameters, "
          f"{summary['train_s']:.0f} s training); final loss {summary['final_train_loss_mean_last_100']:.4f}, "
          f"held-out {summary['held_out_loss_final']:.4f}; K={summary['eval']['k']} executed-action error "
          f"median over frames of min/median/max {ev['per_frame_min']['median']:.4f}/"
          f"{ev['per_frame_median']['median']:.4f}/{ev['per_frame_max']['median']:.4f}")
    return 0
