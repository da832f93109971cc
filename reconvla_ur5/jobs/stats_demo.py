"""``reconvla-ur5 stats-demo``: CQR and SMD on synthetic data with known answers
(:mod:`reconvla_ur5.reliability.synthetic`).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from reconvla_ur5.reliability.cqr import CQR
from reconvla_ur5.reliability.smd import SMD, smd_threshold_quantile
from reconvla_ur5.reliability.synthetic import heteroscedastic_data, true_quantile


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="reconvla-ur5 stats-demo", description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--alpha", type=float, default=0.1, help="miscoverage (default 0.1)")
    p.add_argument("--width", type=int, default=32, help="feature width (default 32)")
    p.add_argument("--n-train", type=int, default=20000)
    p.add_argument("--n-cal", type=int, default=5000)
    p.add_argument("--n-test", type=int, default=20000)
    args = p.parse_args(argv)
    if not 0 < args.alpha < 1 or min(args.width, args.n_train, args.n_cal, args.n_test) < 1:
        p.error("need 0 < --alpha < 1 and positive --width / --n-* values")
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)

    x_tr, d_tr = heteroscedastic_data(args.n_train, args.width, rng)
    x_cal, d_cal = heteroscedastic_data(args.n_cal, args.width, rng)
    x_te, d_te = heteroscedastic_data(args.n_test, args.width, rng)
    tau = 1.0 - args.alpha
    t0 = time.perf_counter()
    try:
        cqr = CQR(taus=(tau,), alpha=args.alpha, seed=args.seed, hidden=(64, 64)).fit(x_tr, d_tr)
        cqr.calibrate(x_cal, d_cal)
    except ValueError as exc:
        print(f"stats-demo: {exc}", file=sys.stderr)
        return 1
    fit_s = time.perf_counter() - t0
    raw, bound = cqr.predict_raw(x_te), cqr.score(x_te)
    truth = true_quantile(x_te, tau)
    print(f"CQR (DIS target, tau={tau:g}, alpha={args.alpha:g}): fit + calibrate {fit_s:.1f} s, "
          f"{cqr.history['epochs_run']} epochs, offset q = {cqr.offset:+.4f} m "
          f"(n_cal = {cqr.n_cal})")
    print(f"  coverage of f_tau(x) + q on {args.n_test} fresh rows: "
          f"{np.mean(d_te <= bound):.3f}  (target {1 - args.alpha:.3f}; raw f_tau alone: "
          f"{np.mean(d_te <= raw):.3f})")
    print(f"  raw quantile vs the true {tau:g}-quantile: correlation "
          f"{np.corrcoef(raw, truth)[0, 1]:.3f}, mean |error| {np.mean(np.abs(raw - truth)):.4f} m "
          f"(true quantile mean {truth.mean():.4f} m)")

    d = 8
    a = rng.standard_normal((d, d))
    cov = a @ a.T / d + 0.1 * np.eye(d)
    mu = rng.standard_normal(d)
    expert = rng.multivariate_normal(mu, cov, size=5000)
    smd = SMD.fit(expert, ridge=1e-6)
    calib = smd.score(rng.multivariate_normal(mu, cov, size=2000))
    smd.threshold = smd_threshold_quantile(calib, 0.99)
    fresh = rng.multivariate_normal(mu, cov, size=5000)
    w, v = np.linalg.eigh(cov)
    outlier = mu + 6.0 * np.sqrt(w[0]) * v[:, 0]  # 6 SD along the tightest direction
    dist = smd.distance(outlier)
    print(f"SMD ({d}-D states, {smd.n_fit} expert states): threshold (0.99-quantile of 2000 "
          f"calibration distances) = {smd.threshold:.3f}; fresh nominal states flagged: "
          f"{np.mean(smd.flag(fresh)):.3%} (expected about 1%)")
    print(f"  outlier 6 SD along the tightest direction: distance {dist:.2f} (true 6.00) -> "
          f"{'FLAGGED' if dist > smd.threshold else 'not flagged'}")
    return 0
