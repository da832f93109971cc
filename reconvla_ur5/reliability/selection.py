"""Choosing the executed chunk among K candidates (the paper's Stage 2 and its baselines)."""

from __future__ import annotations

import numpy as np

from reconvla_ur5.conventions import ACTION_DIM

MODES = ("default", "random", "mean", "cqr")


def select(actions, scores, mode: str, rng: np.random.Generator | None = None
           ) -> tuple[np.ndarray, int | None]:
    """Pick the chunk to execute from ``actions`` (K, H, 7).

    Modes:

    ``default``  candidate 0 (π0's single sample).
    ``random``   ``rng.integers`` over the valid candidates (one draw per call, so a seeded
                 generator reproduces the choice; with all K valid it is ``rng.integers(K)``).
    ``mean``     the element-wise mean of the valid candidates; index ``None``.
    ``cqr``      ``argmin`` of ``scores`` (K,) over the valid candidates (ties → lowest index).

    A candidate is *valid* when its whole chunk is finite and, in ``cqr`` mode, its score is
    finite too: NaN/inf candidates get a score of +inf and are never chosen. When no
    candidate can be chosen — all invalid, or in ``default`` mode candidate 0 invalid — this
    raises ``ValueError``; the control loop then holds the arm rather than move.
    ``scores`` is only read in ``cqr`` mode (pass ``None`` otherwise); ``rng`` only in
    ``random`` mode. Returns ``(chunk (H, 7) float64 copy, index or None)``.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}; got {mode!r}")
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] != ACTION_DIM:
        raise ValueError(f"actions must have shape (K, H, {ACTION_DIM}) with K, H >= 1; got {a.shape}")
    valid = np.isfinite(a).all(axis=(1, 2))
    k = a.shape[0]
    if mode == "cqr":
        if scores is None:
            raise ValueError("mode 'cqr' needs scores of shape (K,)")
        s = np.asarray(scores, dtype=np.float64)
        if s.shape != (k,):
            raise ValueError(f"scores must have shape ({k},) to match actions; got {s.shape}")
        s = np.where(valid & np.isfinite(s), s, np.inf)
        if np.isinf(s).all():
            raise ValueError(f"no candidate has finite actions and a finite score "
                             f"(K={k}); hold the arm")
        i = int(np.argmin(s))
        return a[i].copy(), i
    if not valid.any():
        raise ValueError(f"all {k} candidates have NaN or infinite actions; hold the arm")
    if mode == "default":
        if not valid[0]:
            raise ValueError("candidate 0 has NaN or infinite actions; hold the arm")
        return a[0].copy(), 0
    if mode == "random":
        if rng is None:
            raise ValueError("mode 'random' needs rng (a numpy Generator)")
        idx = np.flatnonzero(valid)
        i = int(idx[rng.integers(idx.size)])
        return a[i].copy(), i
    return a[valid].mean(axis=0), None
