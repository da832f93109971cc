"""State Mahalanobis distance (the paper's state-level failure detector, Algorithm 2).

``μ`` and the unbiased covariance ``Σ`` (N − 1) come from expert states; distances are
``D_M(s) = sqrt((s − μ)ᵀ (Σ + λI)⁻¹ (s − μ))``, computed as ``||L⁻¹(s − μ)||₂`` with the
Cholesky factor ``Σ + λI = L Lᵀ`` and a triangular solve (no explicit inverse): forward
substitution in numpy, for d = 8 within microseconds of LAPACK's, which keeps the import of
``scipy.linalg`` (~0.1 s) out of ``run``'s start-up.

The state of this application is 8-D ``[x, y, z, qx, qy, qz, qw, grip]`` (TCP position in m,
base frame; a unit quaternion with the sign rule of ``reconvla_ur5.conventions``; grip in
[0, 1], 1 closed); the class itself works for any width.

Thresholds: :func:`smd_threshold_quantile` (the paper's γ-quantile of calibration
distances) or :func:`youden_threshold` (a sweep over quantile levels maximising
``J = TPR − α·FPR`` on labelled calibration trajectories).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._checks import boolean_vector, finite_matrix, finite_vector, probability
from ._io import expect_array, load_artifact, save_artifact

_ARTIFACT = "smd"


class SMD:
    """A fitted Gaussian model of nominal states. Build it with :meth:`SMD.fit` or
    :meth:`SMD.load`.

    Attributes: ``mean`` (d,), ``chol`` (d, d) lower Cholesky factor of ``Σ + ridge·I``,
    ``ridge``, ``n_fit`` (number of expert states), and an optional ``threshold`` with a free
    ``threshold_info`` dict (e.g. ``{"method": "quantile", "gamma": 0.99}``) that travel with
    the artifact.
    """

    def __init__(self, mean: np.ndarray, chol: np.ndarray, ridge: float, n_fit: int,
                 threshold: float | None = None, threshold_info: dict | None = None):
        # Checked here as well as in load: a NaN parameter gives NaN distances, which never flag.
        self.mean = finite_vector("SMD mean", mean)
        self.chol = finite_matrix("SMD chol", chol, width=self.mean.shape[0], min_rows=self.mean.shape[0])
        if self.chol.shape[0] != self.mean.shape[0]:
            raise ValueError(f"SMD chol must be ({self.width}, {self.width}); got {self.chol.shape}")
        self.ridge = float(ridge)
        self.n_fit = int(n_fit)
        self.threshold = None if threshold is None else float(threshold)
        self.threshold_info = dict(threshold_info or {})
        self._source = "this SMD"

    @property
    def width(self) -> int:
        return self.mean.shape[0]

    @classmethod
    def fit(cls, S, ridge: float = 1e-6) -> SMD:
        """Fit ``μ`` and ``Σ + ridge·I`` from expert states ``S`` (N, d), N ≥ 2.

        Raises ``ValueError`` when the regularised covariance is singular (or numerically
        so: smallest eigenvalue ≤ d·ε·largest), naming the cure (``ridge > 0``, more or more
        varied states, or dropping constant/collinear components).
        """
        s = finite_matrix("expert states S", S, min_rows=2)
        ridge = float(ridge)
        if not np.isfinite(ridge) or ridge < 0:
            raise ValueError(f"ridge must be a finite number >= 0; got {ridge}")
        n, d = s.shape
        mean = s.mean(axis=0)
        centred = s - mean
        cov = centred.T @ centred / (n - 1) + ridge * np.eye(d)
        singular = _singular(cov)
        if singular:
            raise ValueError(
                f"covariance of the {n} expert states (width {d}) is {singular} with ridge={ridge}; use "
                f"ridge > 0, more varied states, or drop constant/collinear components")
        return cls(mean, np.linalg.cholesky(cov), ridge, n)

    def _states(self, S) -> np.ndarray:
        s = np.asarray(S)
        if s.ndim != 2 or s.shape[1] != self.width:
            raise ValueError(f"states must have shape (n, {self.width}) for {self._source}; "
                             f"got {s.shape}")
        return finite_matrix("states", s)

    def score(self, S) -> np.ndarray:
        """Mahalanobis distances of states ``S`` (n, d) → (n,)."""
        y = _solve_lower(self.chol, (self._states(S) - self.mean).T)
        return np.sqrt(np.einsum("ij,ij->j", y, y))

    def distance(self, s) -> float:
        """Distance of one state ``s`` (d,) — the per-decision path (no batching overhead)."""
        v = np.asarray(s, dtype=np.float64)
        if v.shape != (self.width,):
            raise ValueError(f"state must have shape ({self.width},) for {self._source}; "
                             f"got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"state has NaN or infinite components: {v.tolist()}")
        y = _solve_lower(self.chol, v - self.mean)
        return float(np.sqrt(y @ y))

    def flag(self, S) -> np.ndarray:
        """``score(S) > threshold`` (n,) bool; needs ``threshold`` set."""
        if self.threshold is None:
            raise RuntimeError("SMD has no threshold: set smd.threshold (see "
                               "smd_threshold_quantile / youden_threshold)")
        return self.score(S) > self.threshold

    def save(self, folder) -> Path:
        """Write ``smd.safetensors`` (mean, chol) and ``smd.json`` into ``folder``, atomically."""
        return save_artifact(folder, _ARTIFACT, "SMD", {"mean": self.mean, "chol": self.chol},
                             {"width": self.width, "ridge": self.ridge, "n_fit": self.n_fit,
                              "threshold": self.threshold,
                              "threshold_info": self.threshold_info})

    @classmethod
    def load(cls, folder) -> SMD:
        """Read an artifact written by :meth:`save`; ``ValueError`` naming the file if bad."""
        arrays, cfg = load_artifact(folder, _ARTIFACT, "SMD", ("width", "ridge", "n_fit",
                                                               "threshold"))
        st_path = Path(folder) / f"{_ARTIFACT}.safetensors"
        json_path = Path(folder) / f"{_ARTIFACT}.json"
        d = cfg["width"]
        if not isinstance(d, int) or d < 1:
            raise ValueError(f"{json_path}: field 'width' must be a positive integer; got {d!r}")
        # float64 whatever the file holds: numpy's linalg refuses float16 (a TypeError).
        mean = expect_array(arrays, "mean", (d,), st_path).astype(np.float64)
        chol = expect_array(arrays, "chol", (d, d), st_path).astype(np.float64)
        if not (np.allclose(chol, np.tril(chol)) and (np.diag(chol) > 0).all()):
            raise ValueError(f"{st_path}: tensor 'chol' is not a lower-triangular Cholesky "
                             f"factor with a positive diagonal")
        singular = _singular(chol @ chol.T)
        if singular:  # distances through it would be infinite or noise
            raise ValueError(f"{st_path}: tensor 'chol' gives a covariance that is {singular}; refit "
                             f"with `reconvla-ur5 calibrate smd`")
        ridge, n_fit = cfg["ridge"], cfg["n_fit"]
        if not (isinstance(ridge, (int, float)) and np.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"{json_path}: field 'ridge' must be a number >= 0; got {ridge!r}")
        if not isinstance(n_fit, int) or n_fit < 2:
            raise ValueError(f"{json_path}: field 'n_fit' must be an integer >= 2; got {n_fit!r}")
        thr = cfg["threshold"]
        # Distances are >= 0: a threshold <= 0 would halt every step.
        if thr is not None and not (isinstance(thr, (int, float)) and not isinstance(thr, bool)
                                    and np.isfinite(thr) and thr > 0):
            raise ValueError(f"{json_path}: field 'threshold' must be a positive finite number or null; "
                             f"got {thr!r}")
        info = cfg.get("threshold_info") or {}
        if not isinstance(info, dict):
            raise ValueError(f"{json_path}: field 'threshold_info' must be an object; got {info!r}")
        smd = cls(mean, chol, ridge, n_fit, thr, info)
        smd._source = f"the SMD loaded from {Path(folder)}"
        return smd


def _solve_lower(chol: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``L⁻¹ b`` for the lower-triangular ``chol`` and ``b`` (d,) or (d, n), row by row."""
    y = np.empty_like(b)
    for i in range(chol.shape[0]):
        y[i] = (b[i] - chol[i, :i] @ y[:i]) / chol[i, i]
    return y


def _singular(cov: np.ndarray) -> str | None:
    """How ``cov`` is singular or numerically so (smallest eigenvalue ≤ d·ε·largest, or not
    finite), for a message; None when it is fine."""
    if not np.isfinite(cov).all():
        return "not finite"
    eig = np.linalg.eigvalsh(cov)
    if eig[0] <= max(eig[-1], 0.0) * cov.shape[0] * np.finfo(np.float64).eps:
        return f"singular: smallest eigenvalue {eig[0]:.3g} vs largest {eig[-1]:.3g}"
    return None


def smd_threshold_quantile(calib_distances, gamma: float = 0.99) -> float:
    """The paper's threshold: the γ-quantile of calibration distances (numpy's default linear
    interpolation between order statistics)."""
    d = finite_vector("calib_distances", calib_distances)
    return float(np.quantile(d, probability("gamma", gamma, open_high=False)))


class YoudenCurve(NamedTuple):
    """The sweep behind :func:`youden_threshold`, one entry per grid level."""
    taus: np.ndarray
    thresholds: np.ndarray
    tpr: np.ndarray
    fpr: np.ndarray
    j: np.ndarray


class YoudenResult(NamedTuple):
    """Unpacks as ``tau, threshold, curve = youden_threshold(...)``."""
    tau: float
    threshold: float
    curve: YoudenCurve


DEFAULT_YOUDEN_TAUS = np.round(np.arange(0.5, 1.0 + 1e-9, 0.005), 6)


def youden_threshold(episode_max, failed, calib_distances, taus=None,
                     alpha: float = 2.0) -> YoudenResult:
    """Pick the SMD threshold by a weighted Youden sweep over quantile levels.

    ``episode_max`` (E,): each labelled trajectory's maximum distance; ``failed`` (E,) bool;
    ``calib_distances`` (M,): the distances the thresholds are quantiles of; ``taus``: the
    grid of levels (default 0.5, 0.505, …, 1.0). For each τ, ``t_s`` = τ-quantile of
    ``calib_distances`` (linear interpolation); a trajectory is flagged when its max exceeds
    ``t_s`` (strictly); ``TPR`` = flagged share of failed trajectories, ``FPR`` = flagged
    share of successful ones; ``J = TPR − alpha·FPR`` (false halts weigh ``alpha`` times a
    missed failure). Returns the τ maximising J — ties broken toward the larger τ (the
    higher threshold: fewer halts) — its threshold, and the whole curve.
    """
    emax = finite_vector("episode_max", episode_max)
    fail = boolean_vector("failed", failed, length=emax.size)
    if fail.all() or not fail.any():
        raise ValueError("failed must contain both failed and successful trajectories "
                         f"(got {int(fail.sum())} failed of {fail.size})")
    calib = finite_vector("calib_distances", calib_distances)
    grid = DEFAULT_YOUDEN_TAUS if taus is None else finite_vector("taus", taus)
    if ((grid < 0) | (grid > 1)).any():
        raise ValueError(f"taus must lie in [0, 1]; got min {grid.min()}, max {grid.max()}")
    alpha = float(alpha)
    if not np.isfinite(alpha) or alpha < 0:
        raise ValueError(f"alpha must be a finite number >= 0; got {alpha}")
    thresholds = np.quantile(calib, grid)
    flagged = emax[None, :] > thresholds[:, None]  # (grid, E)
    tpr = flagged[:, fail].mean(axis=1)
    fpr = flagged[:, ~fail].mean(axis=1)
    j = tpr - alpha * fpr
    ties = np.flatnonzero(j == j.max())
    best = int(ties[np.argmax(grid[ties])])
    return YoudenResult(float(grid[best]), float(thresholds[best]),
                        YoudenCurve(grid.copy(), thresholds, tpr, fpr, j))
