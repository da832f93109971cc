"""The ReconVLA reliability layer: CQR action selection and SMD state monitoring.

Public API (all re-exported here)::

    CQR(taus=None, alpha=0.1, seed=0, *, variant="dis", score_tau=None, hidden=(128, 128),
        max_epochs=20, batch_size=512, lr=1e-3, val_fraction=0.1, patience=3,
        num_threads=1, target_dims=6)
        .fit(X, d, groups=None) -> CQR          X (n, L+7) = concat(z_a, â); d (n,) | (n, D)
        .calibrate(X_cal, d_cal, alpha=None)    offset = ⌈(n+1)(1−α)⌉-th smallest residual
        .predict_raw(X) / .score(X, nonfinite="raise"|"nan") -> (n,)
        .predict_quantiles(X), .covers(X, d), .target(a_hat, a_gt)
        .save(folder) / CQR.load(folder)        cqr.safetensors + cqr.json
    VARIANTS = ("dis", "cos", "piw"); variant_target(variant, a_hat, a_gt, dims=6)
    features(latents, actions) -> concat(z_a, â) float32
    conformal_rank(n, alpha) -> ⌈(n+1)(1−α)⌉ (ValueError when > n)
    split_by_episode(episode_ids, fractions, seed) -> tuple of frame-index arrays

    SMD.fit(S, ridge=1e-6) -> SMD; .score(S) (n,); .distance(s) float; .flag(S);
        .threshold; .save(folder) / SMD.load(folder)   smd.safetensors + smd.json
    smd_threshold_quantile(calib_distances, gamma=0.99) -> float
    youden_threshold(episode_max, failed, calib_distances, taus=None, alpha=2.0)
        -> YoudenResult(tau, threshold, curve=YoudenCurve(taus, thresholds, tpr, fpr, j))

    select(actions (K,H,7), scores (K,) | None, mode, rng=None) -> (chunk (H,7), index | None)
        mode in MODES = ("default", "random", "mean", "cqr")

    metrics.spearman / a12 / cliff_delta / cohens_d / auroc (scores, success)
    metrics.wilson_interval(successes, n, z=1.96), metrics.aggregate(step_scores, how),
    metrics.episode_metrics(scores, success)
    baselines.action_instability(executed_actions, window=8) -> ActionInstability(a_pi,
        a_vi, a_ai); baselines.action_instability_series(...)

Bad input raises a one-line ``ValueError`` naming the argument or file; using a model before
``fit``/``calibrate`` raises ``RuntimeError``.
"""

import importlib

# Loaded on first use (PEP 562), so that importing one sub-module (``selection``, ``metrics``)
# does not import the others: ``cqr`` imports torch, seconds that `report` or `run --help` never need.
_EXPORTS = {"CQR": "cqr", "VARIANTS": "cqr", "conformal_rank": "cqr", "features": "cqr", "variant_target": "cqr",
            "MODES": "selection", "select": "selection",
            "SMD": "smd", "YoudenCurve": "smd", "YoudenResult": "smd", "smd_threshold_quantile": "smd",
            "youden_threshold": "smd", "split_by_episode": "split"}
_SUBMODULES = ("baselines", "metrics")

__all__ = ["CQR", "SMD", "MODES", "VARIANTS", "YoudenCurve", "YoudenResult", "baselines",
           "conformal_rank", "features", "metrics", "select", "smd_threshold_quantile",
           "split_by_episode", "variant_target", "youden_threshold"]


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
