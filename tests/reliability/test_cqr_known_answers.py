"""CQR against independent references and hand-worked answers: the conformal rank as an exact
fraction, the pinball loss against sklearn, moments against numpy, offsets as order statistics
of residuals built in the test, early stopping with a frozen model, invariances of the
standardisation, the saved buffers, and full save/load round trips."""

import json
import math
import time
from fractions import Fraction

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file
from scipy.spatial.distance import cosine
from sklearn.metrics import mean_pinball_loss

from reconvla_ur5.reliability import CQR, conformal_rank, features, variant_target
from reconvla_ur5.reliability.cqr import _column_moments, _pinball
from reconvla_ur5.reliability.synthetic import heteroscedastic_data

TINY = {"hidden": (4,), "max_epochs": 2}


def _data(n=200, width=8, seed=0):
    return heteroscedastic_data(n, width, np.random.default_rng(seed))


def _buffers(cqr, folder):
    cqr.save(folder)
    return load_file(folder / "cqr.safetensors")


# ------------------------------------------------------------------ conformal rank
ALPHAS = ["0.05", "0.1", "0.2", "0.25", "0.3", "0.5", "0.7", "0.9"]


@pytest.mark.parametrize("alpha", ALPHAS)
def test_conformal_rank_is_the_exact_ceiling(alpha):
    a = Fraction(alpha)
    for n in range(1, 61):
        k = math.ceil((n + 1) * (1 - a))  # exact rational arithmetic, no float slack needed
        if k > n:
            need = math.ceil((1 - a) / a)
            with pytest.raises(ValueError, match=rf"= {k} exceeds n = {n}; need n >= {need}$"):
                conformal_rank(n, float(alpha))
        else:
            assert conformal_rank(n, float(alpha)) == k, (n, alpha)


@pytest.mark.parametrize("alpha", [0.0, 1.0, 1.5, float("nan")])
def test_conformal_rank_rejects_alpha_outside_the_open_unit_interval(alpha):
    with pytest.raises(ValueError, match="^alpha must lie in"):
        conformal_rank(10, alpha)


# ------------------------------------------------------------------ building blocks
def test_pinball_matches_sklearn_and_a_hand_value():
    rng = np.random.default_rng(0)
    taus = (0.1, 0.5, 0.9)
    pred, y = rng.normal(size=(50, 3, 2)), rng.normal(size=(50, 1, 2))
    got = _pinball(torch.tensor(pred), torch.tensor(y),
                   torch.tensor(taus, dtype=torch.float64).view(1, -1, 1)).item()
    ref = np.mean([mean_pinball_loss(y[:, 0].ravel(), pred[:, t].ravel(), alpha=tau)
                   for t, tau in enumerate(taus)])
    assert got == pytest.approx(ref, rel=1e-12)
    # tau 0.9: under-prediction by 2 costs 0.9 * 2, over-prediction by 1 costs 0.1 * 1.
    hand = _pinball(torch.tensor([[[1.0]], [[1.0]]]), torch.tensor([[[3.0]], [[0.0]]]),
                    torch.tensor([0.9]).view(1, -1, 1))
    assert hand.item() == pytest.approx((1.8 + 0.1) / 2)


def test_column_moments_match_numpy_across_chunks():
    rng = np.random.default_rng(1)
    x = (rng.normal(size=(10, 3)) * [1.0, 10.0, 0.1] + [5.0, -3.0, 0.0]).astype(np.float32)
    rows = np.array([0, 2, 3, 5, 7, 8, 9])  # 7 rows: chunks of 3, 3 and 1
    mean, std = _column_moments(x, rows, chunk=3)
    sub = x[rows].astype(np.float64)
    np.testing.assert_allclose(mean, sub.mean(axis=0), rtol=1e-13)
    np.testing.assert_allclose(std, sub.std(axis=0), rtol=1e-12)  # population std
    # float64 accumulation: 2**24 + 1 is not representable in float32.
    mean, std = _column_moments(np.array([[2.0 ** 24], [1.0]], np.float32), np.arange(2))
    assert mean[0] == (2.0 ** 24 + 1) / 2 and std[0] == (2.0 ** 24 - 1) / 2


def test_eval_loss_is_the_row_weighted_pinball_over_chunks():
    class Echo(torch.nn.Module):  # predicts its first feature
        def scaled(self, x):
            return x[:, :1].reshape(-1, 1, 1)

    rng = np.random.default_rng(2)
    xt = torch.tensor(rng.normal(size=(9, 2)), dtype=torch.float32)
    yt = torch.tensor(rng.normal(size=(9, 1, 1)), dtype=torch.float32)
    idx = torch.tensor([0, 1, 3, 4, 8])  # chunks of 2, 2 and 1
    got = CQR._eval_loss(Echo(), xt, yt, idx, torch.tensor([0.8]).view(1, -1, 1), chunk=2)
    ref = mean_pinball_loss(yt[idx, 0, 0].numpy(), xt[idx, 0].numpy(), alpha=0.8)
    assert got == pytest.approx(ref, rel=1e-6)


# ------------------------------------------------------------------ constructor
def test_documented_defaults():
    c = CQR()
    assert (c.alpha, c.seed, c.max_epochs, c.batch_size, c.lr) == (0.1, 0, 20, 512, 1e-3)
    assert (c.val_fraction, c.patience, c.num_threads, c.hidden) == (0.1, 3, 1, (128, 128))
    assert (c.variant, c.taus, c.score_tau, c.target_dims) == ("dis", (0.9,), 0.9,
                                                                [0, 1, 2, 3, 4, 5])
    assert (c.offset, c.n_cal, c.feature_width, c.history) == (None, None, None, {})
    assert CQR(alpha=0.3).taus == (0.9,)  # the dis/cos default ignores alpha
    piw = CQR(variant="piw", alpha=0.3)
    assert piw.taus == pytest.approx((0.15, 0.85)) and piw.score_tau is None


def test_score_tau_defaults_to_the_largest_level_and_accepts_any_trained_one():
    assert CQR(taus=(0.9, 0.1, 0.5)).score_tau == 0.9
    c = CQR(taus=(0.9, 0.1, 0.5), score_tau=0.5)
    assert c.taus == (0.1, 0.5, 0.9) and c.score_tau == 0.5
    # The smallest legal values are accepted.
    c = CQR(hidden=(1,), max_epochs=1, batch_size=1, patience=1, num_threads=1)
    assert c.hidden == (1,) and CQR(hidden=()).hidden == ()


@pytest.mark.parametrize("kwargs, match", [
    ({"alpha": 0.0}, "^alpha must lie in"),
    ({"taus": (0.9, 1.2)}, "^taus entry must lie in"),
    ({"val_fraction": 1.0}, "^val_fraction must lie in"),
    ({"taus": ()}, "^taus must be distinct"),
    ({"taus": (0.9, 0.9)}, "^taus must be distinct"),
    ({"variant": "piw", "taus": (0.1, 0.9, 0.95)}, "^variant 'piw' needs"),
    ({"variant": "piw", "taus": (0.6, 0.9)}, "^variant 'piw' needs"),
    ({"variant": "piw", "taus": (0.5, 0.9)}, "^variant 'piw' needs"),
    ({"variant": "piw", "taus": (0.1, 0.5)}, "^variant 'piw' needs"),
    ({"variant": "piw", "taus": (0.1,)}, "^variant 'piw' needs"),
    ({"hidden": (4, 0)}, r"^hidden widths must be positive; got \(4, 0\)"),
    ({"max_epochs": 0}, "^max_epochs, batch_size, patience and num_threads must be >= 1"),
    ({"batch_size": 0}, "^max_epochs, batch_size, patience and num_threads must be >= 1"),
    ({"patience": 0}, "^max_epochs, batch_size, patience and num_threads must be >= 1"),
    ({"num_threads": 0}, "^max_epochs, batch_size, patience and num_threads must be >= 1"),
    ({"target_dims": [0, 0]}, "^dims must select"),
    ({"taus": (0.9,), "score_tau": 0.5}, r"^score_tau=0.5 is not one of taus=\(0.9,\)$"),
    ({"variant": "dist"}, "^variant must be one of dis, cos, piw; got 'dist'"),
])
def test_constructor_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CQR(**kwargs)


# ------------------------------------------------------------------ targets and features
A_HAT = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5],
                  [0.0, 3.0, 0.0, 0.0, 0.0, 4.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
A_GT = np.array([[2.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                 [0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                 [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]])


def test_dis_and_cos_targets_against_hand_values_and_scipy():
    np.testing.assert_allclose(variant_target("dis", A_HAT, A_GT), [math.sqrt(5), 4.0, 1.0])
    cos = variant_target("cos", A_HAT, A_GT)
    np.testing.assert_allclose(cos[:2], [1 - 1 / math.sqrt(2), 1 - 9 / 15])
    np.testing.assert_allclose(cos[:2], [cosine(A_HAT[i, :6], A_GT[i, :6]) for i in range(2)])
    assert cos[2] == 1.0  # zero vector: c = 0 instead of NaN


@pytest.mark.parametrize("dims, cols", [(1, [0]), (3, [0, 1, 2]), (np.int64(2), [0, 1]), (7, list(range(7))), ([6, 0], [6, 0])])
def test_dims_as_count_or_indices_in_the_given_order(dims, cols):
    np.testing.assert_allclose(variant_target("piw", A_HAT, A_GT, dims=dims),
                               A_GT[:, cols] - A_HAT[:, cols])


def test_a_model_builds_its_target_on_its_own_dims():
    np.testing.assert_allclose(CQR(target_dims=[6]).target(A_HAT, A_GT), [0.5, 0.0, 1.0])  # grip
    np.testing.assert_allclose(CQR(variant="piw", target_dims=2).target(A_HAT, A_GT),
                               [[1.0, 2.0], [0.0, 0.0], [0.0, 0.0]])


@pytest.mark.parametrize("dims", [[], [0, 0], [-1], [7], [2, 7], 0, 8])
def test_bad_dims_are_rejected(dims):
    with pytest.raises(ValueError, match=r"^dims must select distinct action components in 0\.\.6;"):
        variant_target("dis", A_HAT, A_GT, dims=dims)


@pytest.mark.parametrize("a_hat, a_gt, match", [
    (A_HAT[:2], A_GT, r"^a_hat and a_gt must have the same shape; got \(2, 7\) and \(3, 7\)"),
    (A_HAT[:, :6], A_GT, "^a_hat has 6 features per row; expected 7"),
    (A_HAT, A_GT[:, :6], "^a_gt has 6 features per row; expected 7"),
    (np.where(np.eye(3, 7) > 0, np.nan, A_HAT), A_GT, "^a_hat has NaN"),
    (A_HAT, np.where(np.eye(3, 7) > 0, np.inf, A_GT), "^a_gt has NaN"),
])
def test_bad_action_pairs_are_rejected(a_hat, a_gt, match):
    with pytest.raises(ValueError, match=match):
        variant_target("dis", a_hat, a_gt)
    with pytest.raises(ValueError, match="^variant must be one of dis, cos, piw; got 'l2'"):
        variant_target("l2", A_HAT, A_GT)


def test_features_for_one_three_and_batched_shapes():
    x = features(np.arange(4), np.arange(7) + 10.0)  # one candidate, 1-D
    np.testing.assert_array_equal(x, [0, 1, 2, 3, 10, 11, 12, 13, 14, 15, 16])
    assert x.dtype == np.float32
    z, a = np.ones((2, 3, 4)), np.zeros((2, 3, 7), np.float32)  # (K, T, ·): joins the last axis
    x = features(z, a)
    assert x.shape == (2, 3, 11) and x.dtype == np.float32
    assert (x[..., :4] == 1).all() and (x[..., 4:] == 0).all()
    for bad in (np.zeros((5, 6)), np.zeros(())):
        with pytest.raises(ValueError, match="^actions must end in 7 components"):
            features(np.zeros((5, 4)), bad)
    with pytest.raises(ValueError, match="must share their leading shape"):
        features(np.zeros((2, 4, 4)), a)


# ------------------------------------------------------------------ training, known answers
@pytest.mark.parametrize("max_epochs, patience, runs", [(10, 3, 4), (10, 1, 2), (2, 5, 2),
                                                          (3, 9, 3), (1, 3, 1)])
def test_a_frozen_model_stops_after_patience_epochs(max_epochs, patience, runs):
    # lr = 0: the validation loss never changes, so epoch 1 stays best and every later epoch
    # is stale; training ends after `patience` stale epochs or at max_epochs.
    x, d = _data(100)
    cqr = CQR(hidden=(4,), lr=0.0, max_epochs=max_epochs, patience=patience).fit(x, d)
    assert cqr.history["epochs_run"] == runs and cqr.history["best_epoch"] == 1


def test_a_perfect_fit_has_zero_loss_and_still_stops():
    # Constant features and target, no hidden layer: the initial output is the target itself.
    # 0.1 is not a float32 number: the loss is zero because targets and model share float32.
    x, d = np.full((40, 3), 2.5, np.float32), np.full(40, 0.1)
    cqr = CQR(hidden=(), lr=0.0, max_epochs=10, patience=2).fit(x, d)
    assert cqr.history["best_val_pinball_scaled"] == 0.0
    assert cqr.history["epochs_run"] == 3 and cqr.history["best_epoch"] == 1
    np.testing.assert_array_equal(cqr.predict_raw(x[:3]), np.float32(0.1))


def test_training_keeps_improving_past_the_first_epoch():
    x, d = _data(1000)
    cqr = CQR(hidden=(16,), lr=3e-3, max_epochs=6, patience=2).fit(x, d)
    assert cqr.history["best_epoch"] > 2
    # Noise-free linear target, linear model: the loss keeps falling far below 1e-2.
    rng = np.random.default_rng(0)
    x = rng.standard_normal((300, 3)).astype(np.float32)
    cqr = CQR(hidden=(), lr=0.02, max_epochs=40, batch_size=16, patience=5).fit(x, 5 + 2 * x[:, 0])
    assert cqr.history["best_val_pinball_scaled"] < 3e-3


def test_an_untrained_model_starts_at_the_empirical_quantile():
    x, d = _data(400, seed=3)
    d = 40 * d  # target scale far from 1
    cqr = CQR(hidden=(16,), lr=0.0, max_epochs=1).fit(x, d)
    gap = np.abs(cqr.predict_raw(x) - np.quantile(d, 0.9))
    assert gap.max() < 0.3 * d.std()


def test_one_epoch_with_one_batch_is_one_adam_step(tmp_path):
    # Adam's first step moves every parameter by lr (|g| / (|g| + eps) ~ 1).
    rng = np.random.default_rng(4)
    x, d = rng.standard_normal((100, 5)).astype(np.float32), np.abs(rng.standard_normal(100))
    frozen = _buffers(CQR(hidden=(), lr=0.0, max_epochs=1).fit(x, d), tmp_path / "a")
    for bs, steps in ((90, 1), (500, 1), (30, 3)):
        moved = _buffers(CQR(hidden=(), lr=1e-3, max_epochs=1, batch_size=bs).fit(x, d),
                         tmp_path / f"b{bs}")
        delta = np.concatenate([np.abs(moved[k] - frozen[k]).ravel() for k in frozen
                                if k.startswith("net.")])
        assert delta.max() <= steps * 1e-3 * 1.01 and np.median(delta) > 0.9e-3, (bs, delta)
        if steps > 1:
            assert delta.max() > 1.1e-3


def test_a_single_training_row_is_trained_on():
    x, d = _data(2)  # one row for training, one held out
    frozen = CQR(hidden=(3,), lr=0.0, max_epochs=1).fit(x, d)
    trained = CQR(hidden=(3,), lr=0.1, max_epochs=1).fit(x, d)
    assert (frozen.history["train_rows"], frozen.history["val_rows"]) == (1, 1)
    assert not np.array_equal(frozen.predict_raw(x), trained.predict_raw(x))


def test_held_out_rows_do_not_train_the_model(tmp_path):
    # Two episodes with constant feature and target (1 -> 1, 2 -> 3), one held out. Trained on
    # its own episode alone, both heads stay at that episode's target; had the other episode
    # leaked in, one head would drift towards it.
    x = np.repeat([[1.0], [2.0]], 20, axis=0).astype(np.float32)
    cqr = CQR(taus=(0.1, 0.9), hidden=(), lr=0.02, max_epochs=8, patience=8, batch_size=2,
              val_fraction=0.5).fit(x, np.repeat([1.0, 3.0], 20), groups=np.repeat([0, 1], 20))
    x_train = _buffers(cqr, tmp_path)["x_mean"][0]  # which episode trained
    np.testing.assert_allclose(cqr.predict_quantiles(np.float32([[x_train]])),
                               2 * x_train - 1, atol=0.05)


@pytest.mark.parametrize("n, val_fraction, n_val", [(10, 0.1, 1), (3, 0.1, 1), (26, 0.1, 3),
                                                     (24, 0.1, 2), (40, 0.25, 10)])
def test_rows_held_out_for_early_stopping(n, val_fraction, n_val):
    x, d = _data(n)
    h = CQR(val_fraction=val_fraction, **TINY).fit(x, d).history
    assert (h["val_rows"], h["train_rows"]) == (n_val, n - n_val)


def test_too_few_rows_to_hold_out_and_bad_groups():
    x, d = _data(50)
    with pytest.raises(ValueError, match="^X_train has 2 rows; too few to hold out 2 for"):
        CQR(val_fraction=0.95, **TINY).fit(x[:2], d[:2])
    with pytest.raises(ValueError, match=r"^X_train needs at least 2 rows"):
        CQR(**TINY).fit(x[:1], d[:1])
    with pytest.raises(ValueError, match=r"^d_train has 49 entries; expected 50"):
        CQR(**TINY).fit(x, d[:49])
    with pytest.raises(ValueError, match=r"shape \(50,\); got \(49,\)$"):
        CQR(**TINY).fit(x, d, groups=np.arange(49))


def test_seeded_fits_are_repeatable_with_groups_and_spare_the_global_rng():
    x, d = _data(400)
    groups = np.repeat(np.arange(20), 20)
    state = torch.random.get_rng_state()
    a = CQR(seed=4, **TINY).fit(x, d, groups=groups).predict_raw(x)
    assert torch.equal(torch.random.get_rng_state(), state)  # fit draws from its own generators
    b = CQR(seed=4, **TINY).fit(x, d, groups=groups).predict_raw(x)
    np.testing.assert_array_equal(a, b)


def test_fit_seconds_is_the_wall_time_of_fit():
    x, d = _data(100)
    t0 = time.perf_counter()
    cqr = CQR(**TINY).fit(x, d)
    assert 0 < cqr.history["fit_seconds"] <= time.perf_counter() - t0


def test_divergence_is_reported():
    x, d = _data(100)
    with pytest.raises(ValueError, match=r"^CQR training diverged at epoch 1 .*lower lr \(now 1e\+30\)"):
        CQR(hidden=(8, 8), lr=1e30, max_epochs=3).fit(x, d)


# ------------------------------------------------------------------ invariances and buffers
def test_power_of_two_rescaling_of_features_or_target_changes_nothing():
    # Scaling by 4 (or 1024) is exact in binary floating point, so standardisation undoes it
    # bit for bit and training follows the same path.
    x, d = _data(300)
    kw = {"hidden": (8,), "max_epochs": 3, "seed": 1}
    base = CQR(**kw).fit(x, d).predict_raw(x)
    np.testing.assert_array_equal(CQR(**kw).fit(4 * x, d).predict_raw(4 * x), base)
    np.testing.assert_array_equal(CQR(**kw).fit(x, 1024 * d).predict_raw(x), 1024 * base)
    np.testing.assert_allclose(CQR(**kw).fit(x, 1000 * d).predict_raw(x), 1000 * base, rtol=1e-5)


def test_shifting_features_changes_nothing():
    x, d = _data(300)
    x = np.round(x * 256) / 256  # on a grid, so that x + 8 is exact in float32
    kw = {"hidden": (8,), "max_epochs": 3, "seed": 1}
    base = CQR(**kw).fit(x, d).predict_raw(x)
    np.testing.assert_allclose(CQR(**kw).fit(x + 8, d).predict_raw(x + 8), base, rtol=1e-5)


def test_saved_standardisation_and_target_scale(tmp_path):
    rng = np.random.default_rng(5)
    n = 600
    x = np.column_stack([rng.normal(3, 0.5, n), rng.normal(-2, 1e-6, n), np.full(n, 7.25),
                         rng.normal(0, 100, n)]).astype(np.float32)
    d = np.abs(rng.normal(0, 0.05, n))
    buf = _buffers(CQR(**TINY).fit(x, d), tmp_path / "dis")
    # The training rows are 90 % of the data: their moments are close to the full data's.
    mean, std = x.mean(axis=0, dtype=np.float64), x.std(axis=0, dtype=np.float64)
    assert (np.abs(buf["x_mean"] - mean) <= 0.1 * std + 1e-6 * np.abs(mean)).all()
    np.testing.assert_allclose(buf["x_inv_std"][[0, 1, 3]], 1 / x.std(axis=0)[[0, 1, 3]], rtol=0.1)
    assert buf["x_mean"][2] == 7.25 and buf["x_inv_std"][2] == 1.0  # constant: centre only
    np.testing.assert_allclose(buf["t_scale"], [d.std()], rtol=0.1)
    assert _buffers(CQR(**TINY).fit(x, np.full(n, 0.3)), tmp_path / "c")["t_scale"][0] == 1.0
    r = rng.normal(0, 1, (n, 3)) * [1e-3, 1e-2, 1e-1]  # piw: one scale per dimension
    buf = _buffers(CQR(variant="piw", target_dims=3, **TINY).fit(x, r), tmp_path / "piw")
    np.testing.assert_allclose(buf["t_scale"], r.std(axis=0), rtol=0.1)


def test_spread_thresholds_are_strict(tmp_path):
    # Two identical episodes, half held out: the training rows are exactly one episode.
    groups, kw = np.repeat([0, 1], 6), {"val_fraction": 0.5, **TINY}
    col = np.float32(["1.7320506e-08", "-1.7320506e-08", "8.640312e-12", "-8.640312e-12",
                      "2.747313e-13", "-2.747313e-13"])
    assert np.std(col.astype(np.float64)) == 1e-8  # exactly the 'constant feature' threshold
    x = np.tile(np.column_stack([col, np.arange(6.0)]), (2, 1)).astype(np.float32)
    buf = _buffers(CQR(**kw).fit(x, np.arange(12.0), groups=groups), tmp_path / "x")
    assert buf["x_inv_std"][0] == np.float32(1e8)  # std < 1e-8 is constant; 1e-8 is not
    d = np.tile([-1e-12, 1e-12], 6)
    assert np.std(d[:6]) == 1e-12  # exactly the 'constant target' threshold
    buf = _buffers(CQR(**kw).fit(x, d, groups=groups), tmp_path / "d")
    assert buf["t_scale"][0] == 1.0  # a spread must exceed 1e-12 to count


# ------------------------------------------------------------------ heads, offsets, coverage
def test_each_head_tracks_its_own_quantile():
    x, d = _data(3000, seed=6)
    cqr = CQR(taus=(0.1, 0.5, 0.9), hidden=(16,), max_epochs=10, seed=0).fit(x, d)
    x_te, d_te = _data(4000, seed=7)
    q = cqr.predict_quantiles(x_te)
    assert q.shape == (4000, 3)
    for t, tau in enumerate(cqr.taus):  # each head covers its own share of fresh data
        assert abs(np.mean(d_te <= q[:, t]) - tau) < 0.04, tau
    np.testing.assert_array_equal(cqr.predict_raw(x_te), q[:, 2])  # score_tau = the largest


def test_offset_uses_the_score_tau_head_and_covers_exactly_k_calibration_rows():
    x, d = _data(500, seed=8)
    cqr = CQR(taus=(0.5, 0.9), score_tau=0.5, **TINY).fit(x, d)
    x_cal, _ = _data(19, seed=9)
    median = cqr.predict_quantiles(x_cal)[:, 0]
    np.testing.assert_array_equal(cqr.predict_raw(x_cal), median)
    residuals = np.random.default_rng(0).permutation(np.arange(1.0, 20.0)) * 0.01
    d_cal = median + residuals
    cqr.calibrate(x_cal, d_cal, alpha=0.2)  # rank ceil(20 * 0.8) = 16 of 19
    assert cqr.offset == pytest.approx(0.16, abs=1e-9) and (cqr.alpha, cqr.n_cal) == (0.2, 19)
    assert cqr.covers(x_cal, d_cal).sum() == 16  # the rank-16 row sits on the bound: covered
    np.testing.assert_allclose(cqr.score(x_cal), median + 0.16, rtol=1e-12)
    np.testing.assert_array_equal(cqr.covers(x_cal, d_cal), residuals <= 0.16 + 1e-12)


@pytest.mark.parametrize("skew", [1.0, -1.0])
def test_piw_offset_is_the_order_statistic_of_box_violations(skew):
    rng = np.random.default_rng(10)
    # Skewed residuals: the upper (skew > 0) or the lower edge dominates the score.
    x = rng.standard_normal((400, 8)).astype(np.float32)
    r = skew * rng.exponential(0.01, (400, 3))
    cqr = CQR(variant="piw", target_dims=3, **TINY).fit(x, r)
    x_cal = rng.standard_normal((19, 8)).astype(np.float32)
    q = cqr.predict_quantiles(x_cal)
    assert q.shape == (19, 2, 3)
    lo, hi = q[:, 0], q[:, 1]
    excess = np.arange(1.0, 20.0) * 1e-3  # row j leaves the box by excess[j] in one dimension
    y = (lo + hi) / 2
    for j, k in enumerate(rng.integers(0, 3, 19)):
        y[j, k] = hi[j, k] + excess[j] if j % 2 else lo[j, k] - excess[j]
    cqr.calibrate(x_cal, y, alpha=0.1)  # rank 18 of 19
    assert cqr.offset == pytest.approx(0.018, abs=1e-9)
    np.testing.assert_array_equal(cqr.covers(x_cal, y), excess <= 0.018 + 1e-12)
    # score: max(||lo - q||, ||hi + q||), per row.
    expect = [max(np.linalg.norm(lo[j] - 0.018), np.linalg.norm(hi[j] + 0.018)) for j in range(19)]
    np.testing.assert_allclose(cqr.score(x_cal), expect, rtol=1e-6)
    np.testing.assert_allclose(cqr.predict_raw(x_cal),
                               [max(np.linalg.norm(lo[j]), np.linalg.norm(hi[j])) for j in range(19)],
                               rtol=1e-6)


def test_piw_target_shape_checks():
    rng = np.random.default_rng(11)
    x, r = rng.standard_normal((100, 8)).astype(np.float32), rng.normal(0, 0.01, (100, 6))
    with pytest.raises(ValueError, match="^d_train has 5 features per row; expected 6"):
        CQR(variant="piw", **TINY).fit(x, r[:, :5])
    with pytest.raises(ValueError, match="^d_train has 99 rows; X has 100"):
        CQR(variant="piw", **TINY).fit(x, r[:99])
    r[3, 2] = np.nan
    with pytest.raises(ValueError, match="^d_train has NaN"):
        CQR(variant="piw", **TINY).fit(x, r)


def test_input_checks_name_their_argument():
    x, d = _data(100)
    cqr = CQR(**TINY).fit(x, d)
    bad = d.copy()
    bad[4] = np.nan
    with pytest.raises(ValueError, match=r"^d_cal has NaN or infinite values at indices \[4\]"):
        cqr.calibrate(x, bad)
    cqr.calibrate(x, d)
    with pytest.raises(ValueError, match=r"^d has NaN or infinite values at indices \[4\]"):
        cqr.covers(x, bad)
    huge = x.astype(np.float64)
    huge[3, 1] = 1e300  # finite in float64, inf in the model's float32
    with pytest.raises(ValueError, match=r"^X_cal has NaN or infinite values in rows \[3\]"):
        cqr.calibrate(huge, d)
    nan_x = x.copy()
    nan_x[[2, 4], 0] = np.nan
    with pytest.raises(ValueError, match=r"^X has NaN or infinite values in rows \[2, 4\]"):
        cqr.score(nan_x)
    for f in (cqr.score, cqr.predict_raw):  # "nan": NaN for the bad rows, the rest as usual
        got = f(nan_x, nonfinite="nan")
        assert np.isnan(got[[2, 4]]).all()
        np.testing.assert_array_equal(np.delete(got, [2, 4]), np.delete(f(x), [2, 4]))
    # A linear model maps an infinite feature to an infinite output: "nan" still says NaN.
    inf_x = x.copy()
    inf_x[1, 0] = np.inf
    got = CQR(hidden=(), max_epochs=1).fit(x, d).predict_raw(inf_x, nonfinite="nan")
    assert np.isnan(got[1]) and np.isfinite(np.delete(got, 1)).all()
    with pytest.raises(ValueError, match="^nonfinite must be 'raise' or 'nan'; got 'skip'"):
        cqr.predict_raw(x, nonfinite="skip")
    with pytest.raises(ValueError, match=r"^X must be a 2-D array \(n, features\); got shape \(8,\)"):
        cqr.predict_raw(x[0])
    with pytest.raises(ValueError, match="^alpha must lie in"):
        cqr.calibrate(x, d, alpha=1.0)
    with pytest.raises(ValueError, match="^X_cal has 9 features per row; expected 8"):
        cqr.calibrate(np.hstack([x, x[:, :1]]), d)
    with pytest.raises(ValueError, match=r"^X has 7 features per row but this CQR expects 8 "):
        cqr.predict_raw(x[:, :7])
    # float64 input is rounded to float32 exactly as the model's own cast does.
    np.testing.assert_array_equal(cqr.predict_raw(x.astype(np.float64)), cqr.predict_raw(x))
    np.testing.assert_array_equal(CQR(**TINY).fit(x.astype(np.float64), d).predict_raw(x),
                                  CQR(**TINY).fit(x, d).predict_raw(x))


def test_unfitted_and_uncalibrated_models_say_so():
    x, d = _data(30)
    with pytest.raises(RuntimeError, match="not fitted"):
        CQR().calibrate(x, d)
    with pytest.raises(RuntimeError, match="not fitted"):
        CQR().predict_quantiles(x)
    with pytest.raises(RuntimeError, match="not fitted: nothing to save"):
        CQR().save("unused")
    for call in (CQR().score, lambda x: CQR().covers(x, d)):
        with pytest.raises(RuntimeError, match="not calibrated"):
            call(x)
    cqr = CQR(**TINY).fit(x, d).calibrate(x, d)
    cqr.fit(x, d)  # refitting discards the calibration
    assert cqr.offset is None and cqr.n_cal is None
    with pytest.raises(RuntimeError, match="not calibrated"):
        cqr.covers(x, d)


# ------------------------------------------------------------------ persistence
def _same_predictions(a, b, x, d):
    np.testing.assert_array_equal(a.predict_quantiles(x), b.predict_quantiles(x))
    np.testing.assert_array_equal(a.predict_raw(x), b.predict_raw(x))
    if a.offset is not None:
        np.testing.assert_array_equal(a.score(x), b.score(x))
        np.testing.assert_array_equal(a.covers(x, d), b.covers(x, d))


CONFIG = ("variant", "taus", "score_tau", "alpha", "offset", "n_cal", "feature_width", "hidden",
          "target_dims", "seed", "max_epochs", "batch_size", "lr", "val_fraction", "patience",
          "num_threads", "history")


def test_round_trip_keeps_every_setting_and_prediction(tmp_path):
    x, d = _data(300)
    cqr = CQR(taus=(0.1, 0.5, 0.9), score_tau=0.5, alpha=0.2, seed=3, hidden=(6, 5),
              max_epochs=2, batch_size=64, lr=2e-3, val_fraction=0.2, patience=2, num_threads=1,
              target_dims=[0, 1, 2]).fit(x, d).calibrate(x, d)
    loaded = CQR.load(cqr.save(tmp_path / "a" / "b"))  # nested folders are created
    for name in CONFIG:
        assert getattr(loaded, name) == getattr(cqr, name), name
    _same_predictions(cqr, loaded, x, d)
    with pytest.raises(ValueError, match=r"but the CQR model loaded from .*b expects 8"):
        loaded.predict_raw(x[:, :7])
    loaded.fit(x, d)  # a refitted model is no longer the file's
    with pytest.raises(ValueError, match=r"but this CQR expects 8"):
        loaded.predict_raw(x[:, :7])


def test_round_trip_of_piw_cos_uncalibrated_and_one_feature_models(tmp_path):
    rng = np.random.default_rng(12)
    x, r = rng.standard_normal((200, 8)).astype(np.float32), rng.normal(0, 0.01, (200, 3))
    piw = CQR(variant="piw", alpha=0.3, target_dims=[0, 2, 4], **TINY).fit(x, r).calibrate(x, r)
    loaded = CQR.load(piw.save(tmp_path / "piw"))
    assert (loaded.variant, loaded.taus, loaded.target_dims) == ("piw", piw.taus, [0, 2, 4])
    _same_predictions(piw, loaded, x, r)
    d = np.abs(r[:, 0])
    cos = CQR(variant="cos", **TINY).fit(x, d)
    loaded = CQR.load(cos.save(tmp_path / "cos"))
    assert loaded.variant == "cos" and loaded.offset is None and loaded.n_cal is None
    _same_predictions(cos, loaded, x, d)
    with pytest.raises(RuntimeError, match="not calibrated"):
        loaded.score(x)
    one = CQR(**TINY).fit(x[:, :1], d).calibrate(x[:, :1], d)
    _same_predictions(one, CQR.load(one.save(tmp_path / "one")), x[:, :1], d)
    # Saving again into the same folder replaces the model.
    other = CQR(seed=9, **TINY).fit(x[:, :1], 2 * d).calibrate(x[:, :1], 2 * d)
    _same_predictions(other, CQR.load(other.save(tmp_path / "one")), x[:, :1], d)


def test_load_without_history_gives_an_empty_one(tmp_path):
    x, d = _data(100)
    cqr = CQR(**TINY).fit(x, d)
    cqr.save(tmp_path)
    cfg = json.loads((tmp_path / "cqr.json").read_text())
    assert cfg["history"]["train_rows"] == 90
    del cfg["history"]
    (tmp_path / "cqr.json").write_text(json.dumps(cfg))
    assert CQR.load(tmp_path).history == {}


@pytest.mark.parametrize("edit, match", [
    ({"feature_width": 0}, r"cqr\.json: feature_width must be positive; got 0$"),
    ({"taus": [0.9, 1.5]}, r"cqr\.json: taus entry must lie in"),
    ({"offset": "abc"}, r"cqr\.json: field 'offset' must be a finite number or null; got 'abc'"),
    ({"offset": float("nan")}, r"cqr\.json: field 'offset' must be a finite number or null"),
    ({"offset": float("inf")}, r"cqr\.json: field 'offset' must be a finite number or null"),
    ({"alpha": None}, r"cqr\.json: float\(\) argument"),
    # more layers than tensors: refused from the JSON alone; as many as tensors (7 here) is
    # still a plausible model, so the tensors' shapes decide
    ({"hidden": [4] * 1000}, r"cqr\.json: field 'hidden' has 1000 layers; cqr\.safetensors holds 7 tensors$"),
    ({"hidden": [4] * 7}, r"cqr\.safetensors: tensor 'net\.2\.weight' has shape \(1, 4\); expected \(4, 4\)$"),
    # a size torch cannot describe: torch's own reason, its first line
    ({"feature_width": 2**63}, r"cqr\.json: fields 'feature_width' / 'hidden' out of range: .*Overflow[^\n]*$"),
    ({"hidden": [2**63]}, r"cqr\.json: fields 'feature_width' / 'hidden' out of range: .*Overflow[^\n]*$"),
])
def test_load_rejects_bad_configuration(tmp_path, edit, match):
    x, d = _data(100)
    CQR(**TINY).fit(x, d).calibrate(x, d).save(tmp_path)
    cfg = json.loads((tmp_path / "cqr.json").read_text())
    (tmp_path / "cqr.json").write_text(json.dumps({**cfg, **edit}))
    with pytest.raises(ValueError, match=match):
        CQR.load(tmp_path)


@pytest.mark.parametrize("edit, match", [
    (lambda t: {**t, "extra": np.zeros(2, np.float32)}, r"cqr\.safetensors: unexpected tensor\(s\) extra$"),
    (lambda t: {k: v for k, v in t.items() if k != "t_scale"}, r"cqr\.safetensors: tensor 't_scale' missing"),
    (lambda t: {**t, "x_mean": np.full_like(t["x_mean"], np.nan)},
     r"cqr\.safetensors: tensor 'x_mean' has NaN or infinite values"),
    (lambda t: {**t, "x_mean": np.zeros(3, np.float32)},
     r"cqr\.safetensors: tensor 'x_mean' has shape \(3,\); expected \(8,\)"),
])
def test_load_rejects_bad_tensors(tmp_path, edit, match):
    x, d = _data(100)
    CQR(**TINY).fit(x, d).save(tmp_path)
    st = tmp_path / "cqr.safetensors"
    save_file(edit(load_file(st)), st)
    with pytest.raises(ValueError, match=match):
        CQR.load(tmp_path)
