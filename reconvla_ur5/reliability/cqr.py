"""Conformal quantile regression of the action error (the paper's Stage 1).

A small MLP ``f_τ(x)``, ``x = concat(z_a, â)``, is trained with the pinball loss to predict
upper quantiles of an action-error target; split-conformal calibration on held-out episodes
then adds the offset ``q`` that makes ``f_τ(x) + q`` a finite-sample-valid upper bound.

Score variants (the paper's Table 2, "Uncertainty score design"); :func:`variant_target`
builds each variant's regression target from ``(â, a_gt)``:

``dis`` (default, DIS-CQR)
    target ``d_a = ||â[dims] − a_gt[dims]||₂`` on unnormalised actions, ``dims`` = the first
    six components (translation m, rotation vector rad; the gripper is excluded). Upper CQR
    at ``score_tau``; score ``f_τ(x) + q``.
``cos`` (COS-CQR)
    target ``1 − cos(â[dims], a_gt[dims])`` and the same upper CQR. This is the calibrated
    reading of the paper's ``U = 1 − ĉ^(0.9)``: an upper bound on the dissimilarity, which is
    ``1 −`` a *lower* quantile of the similarity. The paper's literal formula (``1 −`` the
    0.9-quantile of ``c``, i.e. the 0.1-quantile of ``1 − c``) is ``predict_quantiles`` of a
    model fitted with ``taus=(0.1,)``. The cosine uses ``max(|â||a_gt|, 1e-12)`` as its
    denominator, so a zero vector gives ``c = 0`` (target 1) instead of NaN.
``piw`` (PIW-CQR)
    target: the per-dimension residual ``r = a_gt[dims] − â[dims]`` (n, D). One multi-output
    model predicts its ``α/2`` and ``1 − α/2`` quantiles per dimension (so
    ``â^(α/2) = â + lo``, ``â^(1−α/2) = â + hi``). Conformal calibration is box CQR (Romano et
    al. 2019 with a max over dimensions): ``S_j = max_k max(lo_jk − r_jk, r_jk − hi_jk)``,
    and the calibrated interval is ``[lo − q, hi + q]`` in every dimension, jointly covering
    ``r`` with probability ≥ 1 − α. The score is the paper's
    ``max(||â − â^(α/2)||₂, ||â^(1−α/2) − â||₂) = max(||lo − q||₂, ||hi + q||₂)``.

Several ``taus`` may be trained at once (pinball loss averaged over them); ``predict_raw``,
``score`` and ``calibrate`` use the single head ``score_tau`` (default: the largest τ).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from reconvla_ur5.conventions import ACTION_DIM, POSE_DIMS

from ._checks import finite_matrix, finite_vector, probability
from ._io import expect_array, load_artifact, save_artifact
from .split import split_by_episode

VARIANTS = ("dis", "cos", "piw")
DEFAULT_TARGET_DIMS = POSE_DIMS  # [dx, dy, dz, drx, dry, drz]; the grip (index 6) excluded
_COS_EPS = 1e-12
_ARTIFACT = "cqr"


def _dims_list(dims: int | Sequence[int]) -> list[int]:
    if isinstance(dims, (int, np.integer)) and not 0 < dims <= ACTION_DIM:  # before range(2**40) fills the memory
        idx = []
    else:
        idx = list(range(dims)) if isinstance(dims, (int, np.integer)) else [int(i) for i in dims]
    if not idx or len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= ACTION_DIM:
        raise ValueError(f"dims must select distinct action components in 0..{ACTION_DIM - 1}; "
                         f"got {dims!r}")
    return idx


def variant_target(variant: str, a_hat, a_gt, dims: int | Sequence[int] = DEFAULT_TARGET_DIMS
                   ) -> np.ndarray:
    """The regression target of a score variant, from predicted and expert actions.

    ``a_hat``, ``a_gt``: (n, 7) unnormalised actions ``[dx,dy,dz,drx,dry,drz,grip]`` (m, rad).
    ``dims``: how many leading components (an int) or which components (indices) count.
    Returns (n,) for ``dis`` (Euclidean error) and ``cos`` (1 − cosine similarity), and the
    residual ``a_gt − a_hat`` on ``dims``, (n, len(dims)), for ``piw``.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}; got {variant!r}")
    a_hat = finite_matrix("a_hat", a_hat, width=ACTION_DIM)
    a_gt = finite_matrix("a_gt", a_gt, width=ACTION_DIM)
    if a_hat.shape != a_gt.shape:
        raise ValueError(f"a_hat and a_gt must have the same shape; got {a_hat.shape} and "
                         f"{a_gt.shape}")
    idx = _dims_list(dims)
    p, g = a_hat[:, idx], a_gt[:, idx]
    if variant == "dis":
        return np.linalg.norm(p - g, axis=1)
    if variant == "cos":
        denom = np.maximum(np.linalg.norm(p, axis=1) * np.linalg.norm(g, axis=1), _COS_EPS)
        return 1.0 - np.einsum("ij,ij->i", p, g) / denom
    return g - p


def features(latents, actions) -> np.ndarray:
    """The CQR input ``concat(z_a, â)`` along the last axis, as float32.

    ``latents`` (..., L) and ``actions`` (..., 7) with equal leading shapes, e.g. one decision's
    K candidates at the executed step: ``features(c.latents[:, 0], c.actions[:, 0])`` → (K, L+7).
    """
    z = np.asarray(latents)
    a = np.asarray(actions)
    if a.ndim < 1 or a.shape[-1] != ACTION_DIM:
        raise ValueError(f"actions must end in {ACTION_DIM} components; got shape {a.shape}")
    if z.ndim != a.ndim or z.shape[:-1] != a.shape[:-1]:
        raise ValueError(f"latents {z.shape} and actions {a.shape} must share their leading "
                         f"shape (..., L) and (..., {ACTION_DIM})")
    return np.concatenate([z.astype(np.float32, copy=False), a.astype(np.float32, copy=False)],
                          axis=-1)


def conformal_rank(n: int, alpha: float) -> int:
    """The 1-based rank ``⌈(n+1)(1−α)⌉`` of the split-conformal quantile.

    A 1e-9 slack keeps float round-off (e.g. ``(n+1)·0.9`` = 900.0000000000001) from adding
    one. Raises ``ValueError`` when the rank exceeds ``n`` (too few calibration points).
    """
    alpha = probability("alpha", alpha)
    k = math.ceil((n + 1) * (1.0 - alpha) - 1e-9)
    if k > n:
        need = math.ceil((1.0 - alpha) / alpha - 1e-9)
        raise ValueError(f"too few calibration points for alpha={alpha}: the rank "
                         f"ceil((n+1)(1-alpha)) = {k} exceeds n = {n}; need n >= {need}")
    return max(k, 1)


@functools.cache
def _mlp_class():
    """The trainable model (torch, imported only to fit: scoring runs on ``_MLP``'s numpy)."""
    import torch
    from torch import nn

    class _QuantileMLP(nn.Module):
        """Standardise → MLP → (n, n_taus, n_dims) quantiles in target units.

        The standardisation and target scale are buffers, so they travel with the weights.
        """

        def __init__(self, width: int, hidden: Sequence[int], n_taus: int, n_dims: int):
            super().__init__()
            layers: list[nn.Module] = []
            last = width
            for h in hidden:
                layers += [nn.Linear(last, h), nn.ReLU()]
                last = h
            layers.append(nn.Linear(last, n_taus * n_dims))
            self.net = nn.Sequential(*layers)
            self.n_taus, self.n_dims = n_taus, n_dims
            self.register_buffer("x_mean", torch.zeros(width))
            self.register_buffer("x_inv_std", torch.ones(width))
            self.register_buffer("t_scale", torch.ones(n_dims))

        def scaled(self, x: torch.Tensor) -> torch.Tensor:
            out = self.net((x - self.x_mean) * self.x_inv_std)
            return out.view(-1, self.n_taus, self.n_dims)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.scaled(x) * self.t_scale

    return _QuantileMLP


def _pinball(pred, y, taus):
    """Mean pinball loss (torch tensors); ``pred`` (n, T, D), ``y`` (n, 1, D), ``taus`` (1, T, 1)."""
    import torch

    u = y - pred
    return torch.maximum(taus * u, (taus - 1.0) * u).mean()


class _MLP:
    """The fitted model's forward pass in numpy float32, the same operations as the torch
    module's (standardise, Linear + ReLU layers, output, target scale): scoring a decision's
    candidates needs no torch, so a ``run`` does not import it. Its arrays carry the torch
    module's ``state_dict`` names, the artifact's keys."""

    def __init__(self, arrays: dict[str, np.ndarray], n_hidden: int, n_taus: int, n_dims: int):
        self.arrays = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()}
        self.layers = [(self.arrays[f"net.{2 * i}.weight"].T.copy(), self.arrays[f"net.{2 * i}.bias"])
                       for i in range(n_hidden + 1)]
        self.n_taus, self.n_dims = n_taus, n_dims

    @staticmethod
    def shapes(width: int, hidden: Sequence[int], n_taus: int, n_dims: int) -> dict[str, tuple[int, ...]]:
        """Every array's shape, for sizes an array can have (``OverflowError`` past 2**63 − 1)."""
        if max(width, *hidden, n_taus * n_dims) >= 2 ** 63:
            raise OverflowError("a size is 2**63 or more: no array has it")
        out, last = {"x_mean": (width,), "x_inv_std": (width,), "t_scale": (n_dims,)}, width
        for i, h in enumerate([*hidden, n_taus * n_dims]):
            out[f"net.{2 * i}.weight"], out[f"net.{2 * i}.bias"] = (h, last), (h,)
            last = h
        return out

    def __call__(self, x: np.ndarray) -> np.ndarray:
        a = self.arrays
        h = (x - a["x_mean"]) * a["x_inv_std"]
        for i, (w_t, b) in enumerate(self.layers):
            h = h @ w_t + b
            if i < len(self.layers) - 1:
                np.maximum(h, 0.0, out=h)
        return h.reshape(-1, self.n_taus, self.n_dims) * a["t_scale"]


def _column_moments(x: np.ndarray, rows: np.ndarray, chunk: int = 8192
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and population std per column of ``x[rows]`` in float64, in chunks (no copy of
    the whole matrix: 100k × 1031 float32 is 0.4 GB)."""
    mean = np.zeros(x.shape[1])
    for i in range(0, rows.size, chunk):
        mean += x[rows[i:i + chunk]].sum(axis=0, dtype=np.float64)
    mean /= rows.size
    var = np.zeros(x.shape[1])
    for i in range(0, rows.size, chunk):
        var += np.square(x[rows[i:i + chunk]] - mean).sum(axis=0)
    return mean, np.sqrt(var / rows.size)


class CQR:
    """Conformalised quantile model of an action-error target.

    Parameters
    ----------
    taus : quantile levels to train (pinball loss averaged). Default ``(0.9,)`` for ``dis`` and
        ``cos``; ``(α/2, 1 − α/2)`` for ``piw``, which needs exactly two levels around 0.5.
    alpha : miscoverage of the conformal bound (0.1 → 90 % coverage).
    seed : seeds weight initialisation, shuffling and the early-stopping split; with the same
        ``num_threads`` two fits give bit-identical weights.
    variant : ``dis`` | ``cos`` | ``piw`` (see the module docstring).
    score_tau : the head used by ``predict_raw``/``calibrate``/``score`` (``dis``/``cos``);
        default the largest of ``taus``.
    hidden : hidden-layer widths of the MLP (ReLU).
    max_epochs, batch_size, lr : Adam training schedule (minibatches, shuffled each epoch).
    val_fraction, patience : early stopping — ``val_fraction`` of the training rows (of the
        training *episodes* when ``fit`` gets ``groups``) is held out; training stops after
        ``patience`` epochs without improving its pinball loss and keeps the best epoch.
    num_threads : torch threads used inside ``fit`` (restored afterwards).
    target_dims : the action components the target uses (recorded in the artifact so the
        calibration code can rebuild the same target with :meth:`target`).
    """

    def __init__(self, taus: Sequence[float] | None = None, alpha: float = 0.1, seed: int = 0,
                 *, variant: str = "dis", score_tau: float | None = None,
                 hidden: Sequence[int] = (128, 128), max_epochs: int = 20,
                 batch_size: int = 512, lr: float = 1e-3, val_fraction: float = 0.1,
                 patience: int = 3, num_threads: int = 1,
                 target_dims: int | Sequence[int] = DEFAULT_TARGET_DIMS):
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}; got {variant!r}")
        self.alpha = probability("alpha", alpha)
        if taus is None:
            taus = (self.alpha / 2, 1 - self.alpha / 2) if variant == "piw" else (0.9,)
        taus = tuple(sorted(probability("taus entry", t) for t in taus))
        if not taus or len(set(taus)) != len(taus):
            raise ValueError(f"taus must be distinct levels in (0, 1); got {taus}")
        if variant == "piw":
            if len(taus) != 2 or not taus[0] < 0.5 < taus[1]:
                raise ValueError(f"variant 'piw' needs taus=(low, high) with low < 0.5 < high; "
                                 f"got {taus}")
            score_tau = None
        elif score_tau is None:
            score_tau = taus[-1]
        elif float(score_tau) not in taus:
            raise ValueError(f"score_tau={score_tau} is not one of taus={taus}")
        self.taus = taus
        self.variant = variant
        self.score_tau = None if score_tau is None else float(score_tau)
        self.seed = int(seed)
        self.hidden = tuple(int(h) for h in hidden)
        if any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden widths must be positive; got {self.hidden}")
        self.max_epochs, self.batch_size, self.lr = int(max_epochs), int(batch_size), float(lr)
        self.val_fraction = probability("val_fraction", val_fraction)
        self.patience, self.num_threads = int(patience), int(num_threads)
        if min(self.max_epochs, self.batch_size, self.patience, self.num_threads) < 1:
            raise ValueError("max_epochs, batch_size, patience and num_threads must be >= 1")
        self.target_dims = _dims_list(target_dims)
        self.feature_width: int | None = None
        self.offset: float | None = None
        self.n_cal: int | None = None
        self.history: dict = {}
        self._model: _MLP | None = None
        self._source = "this CQR"

    # ---------------------------------------------------------------- targets and shapes
    @property
    def _n_dims(self) -> int:
        return len(self.target_dims) if self.variant == "piw" else 1

    def target(self, a_hat, a_gt) -> np.ndarray:
        """This model's regression target from ``(â, a_gt)`` (see :func:`variant_target`)."""
        return variant_target(self.variant, a_hat, a_gt, self.target_dims)

    def _check_target(self, name: str, d, n: int) -> np.ndarray:
        if self.variant == "piw":
            y = finite_matrix(name, d, width=self._n_dims)
            if y.shape[0] != n:
                raise ValueError(f"{name} has {y.shape[0]} rows; X has {n}")
            return y
        return finite_vector(name, d, length=n)

    # ---------------------------------------------------------------------------- training
    def fit(self, X, d, groups=None) -> CQR:
        """Train on features ``X`` (n, F) and targets ``d`` ((n,), or (n, D) for ``piw``).

        ``groups`` (n,) optional episode ids: the early-stopping hold-out then takes whole
        episodes. Any earlier calibration is discarded. Returns ``self``.
        """
        t0 = time.perf_counter()
        x = finite_matrix("X_train", X, dtype=np.float32, min_rows=2)
        y = self._check_target("d_train", d, x.shape[0]).reshape(x.shape[0], 1, self._n_dims)
        n, width = x.shape
        if groups is not None:
            if np.shape(groups) != (n,):
                raise ValueError(f"groups must hold one episode id per row of X_train, shape "
                                 f"({n},); got {np.shape(groups)}")
            tr_idx, va_idx = split_by_episode(groups, (1 - self.val_fraction, self.val_fraction),
                                              self.seed)
        else:
            perm = np.random.default_rng(self.seed).permutation(n)
            n_val = max(1, round(n * self.val_fraction))
            if n_val >= n:
                raise ValueError(f"X_train has {n} rows; too few to hold out {n_val} for "
                                 f"early stopping")
            tr_idx, va_idx = np.sort(perm[n_val:]), np.sort(perm[:n_val])

        import torch

        prev_threads = torch.get_num_threads()
        torch.set_num_threads(self.num_threads)
        try:
            model = self._train(x, y, tr_idx, va_idx, width)
        finally:
            torch.set_num_threads(prev_threads)
        arrays = {k: v.detach().numpy() for k, v in model.state_dict().items()}
        self._model = _MLP(arrays, len(self.hidden), len(self.taus), self._n_dims)
        self.feature_width = width
        self.offset, self.n_cal = None, None
        self._source = "this CQR"
        self.history["fit_seconds"] = time.perf_counter() - t0
        return self

    def _train(self, x: np.ndarray, y: np.ndarray, tr_idx: np.ndarray, va_idx: np.ndarray, width: int):
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            model = _mlp_class()(width, self.hidden, len(self.taus), self._n_dims)
        gen = torch.Generator().manual_seed(self.seed)

        mean, std = _column_moments(x, tr_idx)
        std[std < 1e-8] = 1.0  # constant features: centre only
        t_scale = y[tr_idx].reshape(-1, self._n_dims).std(axis=0)
        t_scale = np.where(t_scale > 1e-12, t_scale, 1.0)
        model.x_mean.copy_(torch.from_numpy(mean.astype(np.float32)))
        model.x_inv_std.copy_(torch.from_numpy((1.0 / std).astype(np.float32)))
        model.t_scale.copy_(torch.from_numpy(t_scale.astype(np.float32)))

        xt = torch.from_numpy(x)
        yt = torch.from_numpy((y / t_scale).astype(np.float32))
        taus = torch.tensor(self.taus, dtype=torch.float32).view(1, -1, 1)
        tr, va = torch.from_numpy(tr_idx), torch.from_numpy(va_idx)
        # Start the output at the empirical quantiles: the first epochs then refine the
        # conditional shape instead of walking the intercept.
        init = np.quantile(y[tr_idx, 0] / t_scale, self.taus, axis=0)  # (T, D)
        with torch.no_grad():
            model.net[-1].bias.copy_(torch.from_numpy(init.reshape(-1).astype(np.float32)))
            model.net[-1].weight.mul_(0.1)

        opt = torch.optim.Adam(model.parameters(), lr=self.lr)
        best_loss, best_state, best_epoch, stale, epoch = math.inf, None, 0, 0, 0
        for epoch in range(1, self.max_epochs + 1):
            model.train()
            order = tr[torch.randperm(tr.numel(), generator=gen)]
            for i in range(0, order.numel(), self.batch_size):
                b = order[i:i + self.batch_size]
                loss = _pinball(model.scaled(xt[b]), yt[b], taus)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            val = self._eval_loss(model, xt, yt, va, taus)
            if not math.isfinite(val):
                raise ValueError(f"CQR training diverged at epoch {epoch} (non-finite "
                                 f"validation loss); lower lr (now {self.lr})")
            if best_state is None or val < best_loss - 1e-4 * abs(best_loss):
                best_loss, best_epoch, stale = val, epoch, 0
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            else:
                stale += 1
                if stale >= self.patience:
                    break
        model.load_state_dict(best_state)
        model.eval()
        self.history = {"epochs_run": epoch, "best_epoch": best_epoch,
                        "best_val_pinball_scaled": best_loss,
                        "train_rows": int(tr_idx.size), "val_rows": int(va_idx.size)}
        return model

    @staticmethod
    def _eval_loss(model, xt, yt, idx, taus, chunk: int = 8192) -> float:
        import torch

        model.eval()
        total = 0.0
        with torch.no_grad():
            for i in range(0, idx.numel(), chunk):
                b = idx[i:i + chunk]
                total += _pinball(model.scaled(xt[b]), yt[b], taus).item() * b.numel()
        return total / idx.numel()

    # --------------------------------------------------------------------------- inference
    def _heads(self, X, nonfinite: str = "raise") -> np.ndarray:
        """All quantile heads (n, T, D) in target units, float64."""
        if self._model is None:
            raise RuntimeError("CQR is not fitted: call fit() or CQR.load() first")
        x = np.asarray(X)
        if x.ndim != 2:
            raise ValueError(f"X must be a 2-D array (n, features); got shape {x.shape}")
        if x.shape[1] != self.feature_width:
            raise ValueError(f"X has {x.shape[1]} features per row but {self._source} expects "
                             f"{self.feature_width} (latent width + 7)")
        x = np.ascontiguousarray(x, dtype=np.float32)
        if nonfinite == "raise":
            if not np.isfinite(x).all():
                finite_matrix("X", x)  # raises, naming the rows
        elif nonfinite != "nan":
            raise ValueError(f"nonfinite must be 'raise' or 'nan'; got {nonfinite!r}")
        out = self._model(x).astype(np.float64)
        if nonfinite == "nan":
            out[~np.isfinite(x).all(axis=1)] = np.nan
        return out

    def _bound(self, heads: np.ndarray, offset: float) -> np.ndarray:
        if self.variant == "piw":
            lo = np.linalg.norm(heads[:, 0, :] - offset, axis=1)
            hi = np.linalg.norm(heads[:, 1, :] + offset, axis=1)
            return np.maximum(lo, hi)
        return heads[:, self.taus.index(self.score_tau), 0] + offset

    def predict_quantiles(self, X) -> np.ndarray:
        """Every trained head: (n, T) for ``dis``/``cos``, (n, 2, D) for ``piw`` (residual
        quantiles ``a_gt − â`` at the low and high level), without the conformal offset."""
        heads = self._heads(X)
        return heads[:, :, 0] if self.variant != "piw" else heads

    def predict_raw(self, X, *, nonfinite: str = "raise") -> np.ndarray:
        """The uncalibrated score ``f_τ(x)`` (``τ = score_tau``; for ``piw`` the interval score
        with ``q = 0``), shape (n,). ``nonfinite`` as in :meth:`score`."""
        return self._bound(self._heads(X, nonfinite), 0.0)

    def score(self, X, *, nonfinite: str = "raise") -> np.ndarray:
        """The calibrated upper bound ``f_τ(x) + q``, shape (n,); lower = more reliable.

        ``nonfinite="raise"`` (default) rejects rows with NaN/inf with a ``ValueError``;
        ``"nan"`` returns NaN for those rows instead, so one corrupt candidate does not cost
        the whole decision — :func:`select` never picks a NaN-scored candidate.
        """
        if self.offset is None:
            raise RuntimeError("CQR is not calibrated: call calibrate() first")
        return self._bound(self._heads(X, nonfinite), self.offset)

    # ------------------------------------------------------------------------- calibration
    def _conformity(self, heads: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.variant == "piw":
            return np.maximum(heads[:, 0, :] - y, y - heads[:, 1, :]).max(axis=1)
        return y - heads[:, self.taus.index(self.score_tau), 0]

    def calibrate(self, X_cal, d_cal, alpha: float | None = None) -> CQR:
        """Set ``offset`` = the ⌈(n+1)(1−α)⌉-th smallest conformity score on held-out data.

        The calibration rows must come from episodes unseen in ``fit`` (use
        :func:`split_by_episode`). ``alpha`` overrides the constructor's value. Raises
        ``ValueError`` when the rank exceeds n ("too few calibration points for alpha").
        """
        if alpha is not None:
            self.alpha = probability("alpha", alpha)
        heads = self._heads(finite_matrix("X_cal", X_cal, width=self.feature_width,
                                          dtype=np.float32))
        y = self._check_target("d_cal", d_cal, heads.shape[0])
        scores = np.sort(self._conformity(heads, y))
        k = conformal_rank(scores.size, self.alpha)
        self.offset = float(scores[k - 1])
        self.n_cal = int(scores.size)
        return self

    def covers(self, X, d) -> np.ndarray:
        """Whether each calibrated bound covers its true target (n,) bool: ``d ≤ score`` for
        ``dis``/``cos``, the whole residual inside ``[lo − q, hi + q]`` for ``piw``."""
        if self.offset is None:
            raise RuntimeError("CQR is not calibrated: call calibrate() first")
        heads = self._heads(X)
        y = self._check_target("d", d, heads.shape[0])
        return self._conformity(heads, y) <= self.offset

    # ------------------------------------------------------------------------- persistence
    def _config(self) -> dict:
        return {"variant": self.variant, "taus": list(self.taus), "score_tau": self.score_tau,
                "alpha": self.alpha, "offset": self.offset, "n_cal": self.n_cal,
                "feature_width": self.feature_width, "hidden": list(self.hidden),
                "target_dims": self.target_dims, "seed": self.seed,
                "max_epochs": self.max_epochs, "batch_size": self.batch_size, "lr": self.lr,
                "val_fraction": self.val_fraction, "patience": self.patience,
                "num_threads": self.num_threads, "history": self.history}

    def save(self, folder) -> Path:
        """Write ``cqr.safetensors`` (weights, standardisation, target scale) and ``cqr.json``
        (configuration, offset, training summary) into ``folder``, atomically."""
        if self._model is None:
            raise RuntimeError("CQR is not fitted: nothing to save")
        return save_artifact(folder, _ARTIFACT, "CQR", self._model.arrays, self._config())

    @classmethod
    def load(cls, folder) -> CQR:
        """Read an artifact written by :meth:`save`; ``ValueError`` naming the file if it is
        malformed."""
        required = ("variant", "taus", "score_tau", "alpha", "offset", "feature_width", "hidden",
                    "target_dims")
        arrays, cfg = load_artifact(folder, _ARTIFACT, "CQR", required)
        source = Path(folder) / f"{_ARTIFACT}.json"
        keys = ("seed", "max_epochs", "batch_size", "lr", "val_fraction", "patience",
                "num_threads")
        try:
            self = cls(taus=cfg["taus"], alpha=cfg["alpha"], variant=cfg["variant"],
                       score_tau=cfg["score_tau"], hidden=cfg["hidden"],
                       target_dims=cfg["target_dims"], **{k: cfg[k] for k in keys if k in cfg})
            width = int(cfg["feature_width"])
            if width < 1:
                raise ValueError(f"feature_width must be positive; got {width}")
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: int(Infinity)
            raise ValueError(f"{source}: {exc}") from None
        st_path = Path(folder) / f"{_ARTIFACT}.safetensors"
        # The sizes in the JSON are checked against the tensors' shapes: nothing is allocated
        # from them (a corrupt width of 1e9 only fails to match).
        if len(self.hidden) > len(arrays):  # each layer holds tensors
            raise ValueError(f"{source}: field 'hidden' has {len(self.hidden)} layers; "
                             f"{st_path.name} holds {len(arrays)} tensors")
        try:
            expected = _MLP.shapes(width, self.hidden, len(self.taus), self._n_dims)
        except OverflowError as exc:
            raise ValueError(f"{source}: fields 'feature_width' / 'hidden' out of range: "
                             f"OverflowError: {exc}") from None
        extra = sorted(set(arrays) - set(expected))
        if extra:
            raise ValueError(f"{st_path}: unexpected tensor(s) {', '.join(extra)}")
        checked = {k: expect_array(arrays, k, shape, st_path) for k, shape in expected.items()}
        model = _MLP(checked, len(self.hidden), len(self.taus), self._n_dims)
        offset = cfg["offset"]
        if offset is not None and not (isinstance(offset, (int, float))
                                       and math.isfinite(offset)):
            raise ValueError(f"{source}: field 'offset' must be a finite number or null; "
                             f"got {offset!r}")
        self._model, self.feature_width = model, width
        self.offset = None if offset is None else float(offset)
        self.n_cal = cfg.get("n_cal")
        self.history = cfg.get("history", {})
        self._source = f"the CQR model loaded from {Path(folder)}"
        return self
