"""CQR calibration of one cell: build D_τ, train the quantile model, calibrate, report.

D_τ (the paper's "Data preparation"): the policy is run on demonstration observations with
``n_seeds`` noise draws each; every (observation, draw) gives one row
``(z_a, â, a_gt)`` where ``z_a`` and ``â`` belong to the *executed* (first) action of the
chunk and ``a_gt`` is the expert's recorded action at that step. The CQR feature is
``concat(z_a, â)`` (width L + 7); the target is the variant's error (default ``dis``:
``||â[:6] − a_gt[:6]||₂``, unnormalised, gripper excluded).

The rows are split **by episode** into train / calibration / test (rows of one episode —
its frames and its noise draws — are not exchangeable), the quantile model is fitted on
train, the conformal offset on calibration, and coverage is measured on test.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from reconvla_ur5.conventions import ACTION_DIM, CAMERAS
from reconvla_ur5.files import atomic_folder
from reconvla_ur5.policy.protocol import Observation, Policy
from reconvla_ur5.reliability.cqr import CQR, features, variant_target
from reconvla_ur5.reliability.metrics import wilson_interval
from reconvla_ur5.reliability.split import split_by_episode


SPLIT_NAMES = ("train", "calibration", "test")
DEFAULT_SPLIT = (0.6, 0.2, 0.2)
REPORT_JSON = "coverage.json"
REPORT_MD = "coverage.md"


@dataclass(frozen=True)
class DemoStep:
    """One demonstration frame: what the policy saw and what the expert did.

    ``action_gt`` is the recorded 7-D action at this step (``reconvla_ur5.conventions``).
    """

    episode: int
    frame: int
    observation: Observation
    action_gt: np.ndarray


@dataclass(frozen=True)
class DTau:
    """D_τ as flat rows; row r is noise draw ``seeds[r]`` at step ``frames[r]`` of episode
    ``episodes[r]`` (the split unit), from observation ``observations[r]``.

    ``latents`` (N, L) is z_a of the executed action, ``actions`` (N, 7) its â,
    ``actions_gt`` (N, 7) the expert action; all float32, unnormalised actions. Open-loop,
    the ``seeds`` draws of one demonstration frame share an observation; closed-loop every
    row is its own observation (a rollout's state).
    """

    latents: np.ndarray
    actions: np.ndarray
    actions_gt: np.ndarray
    episodes: np.ndarray
    frames: np.ndarray
    seeds: np.ndarray
    observations: np.ndarray

    @property
    def n(self) -> int:
        return self.latents.shape[0]

    @property
    def latent_dim(self) -> int:
        return self.latents.shape[1]

    def features(self) -> np.ndarray:
        """``concat(z_a, â)`` (N, L + 7) float32, the CQR input."""
        return features(self.latents, self.actions)

    def target(self, variant: str) -> np.ndarray:
        """The regression target of ``variant`` (see ``reliability.cqr.variant_target``)."""
        return variant_target(variant, self.actions, self.actions_gt)


def frame_generator(seed: int, episode: int, frame: int) -> torch.Generator:
    """The generator of one frame's noise draws: seeded from (seed, episode, frame), so any
    row of D_τ can be reproduced without replaying the ones before it."""
    mixed = np.random.SeedSequence([int(seed), int(episode), int(frame)]).generate_state(1)
    return torch.Generator().manual_seed(int(mixed[0]))


def build_d_tau(policy: Policy, steps: Iterable[DemoStep], n_seeds: int = 20,
                seed: int = 0) -> DTau:
    """Run ``policy`` on every step's observation with ``n_seeds`` noise draws.

    The draws of one frame come from one batched ``policy.sample(obs, k=n_seeds, gen)``
    call (one prefix, ``n_seeds`` noises — the same as ``n_seeds`` separate seeded calls,
    cheaper); ``policy.reset()`` runs at each new episode. Raises ``ValueError`` when the
    policy returns latents whose width is not ``policy.latent_dim``, or non-finite values.
    """
    if int(n_seeds) < 1:
        raise ValueError(f"--seeds must be a positive integer; got {n_seeds}")
    n_seeds = int(n_seeds)
    lat, act, gt, ep, fr = [], [], [], [], []
    current = None
    for step in steps:
        if step.episode != current:
            policy.reset()
            current = step.episode
        c = policy.sample(step.observation, n_seeds, frame_generator(seed, step.episode,
                                                                      step.frame))
        z, a = np.asarray(c.latents), np.asarray(c.actions)
        if z.ndim != 3 or z.shape[0] != n_seeds or z.shape[2] != policy.latent_dim:
            raise ValueError(f"policy returned latents of shape {z.shape}; expected "
                             f"({n_seeds}, H, {policy.latent_dim}) (policy.latent_dim)")
        if a.shape[0] != n_seeds or a.shape[2] != ACTION_DIM:
            raise ValueError(f"policy returned actions of shape {a.shape}; expected "
                             f"({n_seeds}, H, {ACTION_DIM})")
        if not (np.isfinite(z[:, 0]).all() and np.isfinite(a[:, 0]).all()):
            raise ValueError(f"policy returned NaN/inf at episode {step.episode} frame "
                             f"{step.frame}")
        a_gt = np.asarray(step.action_gt, dtype=np.float32)
        if a_gt.shape != (ACTION_DIM,) or not np.isfinite(a_gt).all():
            raise ValueError(f"action at episode {step.episode} frame {step.frame} must be "
                             f"{ACTION_DIM} finite numbers; got {a_gt.tolist()}")
        lat.append(z[:, 0].astype(np.float32))
        act.append(a[:, 0].astype(np.float32))
        gt.append(np.broadcast_to(a_gt, (n_seeds, ACTION_DIM)))
        ep.append(np.full(n_seeds, step.episode, dtype=np.int64))
        fr.append(np.full(n_seeds, step.frame, dtype=np.int64))
    if not lat:
        raise ValueError("no demonstration steps: D_τ would be empty")
    n_frames = len(lat)
    return DTau(latents=np.concatenate(lat), actions=np.concatenate(act),
                actions_gt=np.concatenate(gt).astype(np.float32), episodes=np.concatenate(ep),
                frames=np.concatenate(fr),
                seeds=np.tile(np.arange(n_seeds, dtype=np.int64), n_frames),
                observations=np.repeat(np.arange(n_frames, dtype=np.int64), n_seeds))


@dataclass(frozen=True)
class Splits:
    """Row indices of D_τ per split, each a set of whole episodes."""

    train: np.ndarray
    calibration: np.ndarray
    test: np.ndarray

    def items(self):
        return zip(SPLIT_NAMES, (self.train, self.calibration, self.test))


def split_d_tau(d_tau: DTau, fractions: Sequence[float] = DEFAULT_SPLIT, seed: int = 0) -> Splits:
    """Split D_τ's rows by episode (``fractions`` = shares of episodes, train/cal/test)."""
    if len(fractions) != 3:
        raise ValueError(f"--split needs three fractions train,calibration,test; got "
                         f"{list(fractions)}")
    return Splits(*split_by_episode(d_tau.episodes, fractions, seed))


def _interval(k: int, n: int) -> list[float]:
    return [float(v) for v in wilson_interval(k, n)]


def coverage_report(model: CQR, d_tau: DTau, splits: Splits) -> dict:
    """Coverage of the calibrated bound on each split, with sample sizes.

    ``coverage`` is the share of test rows whose true target lies under the bound (for
    ``piw``: the residual inside the calibrated box), with a 95 % Wilson interval over rows.
    Rows of one episode are correlated (frames in sequence, ``n_seeds`` draws per frame), so
    the row-level interval is narrower than the truth; the per-episode coverages are reported
    beside it (mean, min, and a Wilson interval over episodes of "episode coverage ≥ 1 − α").
    """
    x, y = d_tau.features(), d_tau.target(model.variant)
    out: dict = {}
    for name, idx in splits.items():
        cov = model.covers(x[idx], y[idx])
        bound = model.score(x[idx])
        raw = model.predict_raw(x[idx])
        eps = d_tau.episodes[idx]
        per_ep = np.array([cov[eps == e].mean() for e in np.unique(eps)])
        k = int(cov.sum())
        ok_eps = int((per_ep >= 1 - model.alpha).sum())
        entry = {
            "rows": int(idx.size),
            "episodes": int(per_ep.size),
            "observations": int(np.unique(d_tau.observations[idx]).size),
            "covered_rows": k,
            "coverage": k / idx.size,
            "coverage_wilson95": _interval(k, idx.size),
            "mean_bound": float(bound.mean()),
            "median_bound": float(np.median(bound)),
            "mean_raw_quantile": float(raw.mean()),
            "episode_coverage_mean": float(per_ep.mean()),
            "episode_coverage_min": float(per_ep.min()),
            "episodes_at_target": ok_eps,
            "episodes_at_target_wilson95": _interval(ok_eps, per_ep.size),
        }
        if model.variant != "piw":
            entry["mean_target"] = float(y[idx].mean())
            entry["raw_coverage"] = float((y[idx] <= raw).mean())
        out[name] = entry
    return out


def fit_and_calibrate(d_tau: DTau, *, variant: str = "dis", taus: Sequence[float] | None = None,
                      alpha: float = 0.1, split: Sequence[float] = DEFAULT_SPLIT,
                      seed: int = 0, cqr_options: dict | None = None
                      ) -> tuple[CQR, Splits, dict]:
    """Split D_τ by episode, fit ``CQR`` on train (early stopping by episode), calibrate the
    offset on calibration and report coverage on every split. Returns (model, splits,
    report-per-split)."""
    splits = split_d_tau(d_tau, split, seed)
    x, y = d_tau.features(), d_tau.target(variant)
    model = CQR(taus, alpha, seed, variant=variant, **(cqr_options or {}))
    model.fit(x[splits.train], y[splits.train], groups=d_tau.episodes[splits.train])
    model.calibrate(x[splits.calibration], y[splits.calibration])
    return model, splits, coverage_report(model, d_tau, splits)


def existing_feature_width(out: Path) -> int | None:
    """``feature_width`` of a CQR artifact already in ``out``, or ``None`` if there is none.

    Read from ``cqr.json`` alone, so a stale artifact of another policy is recognised even when
    its weights would not load any more.
    """
    path = Path(out) / "cqr.json"
    if not path.is_file():
        return None
    try:
        width = json.loads(path.read_text()).get("feature_width")
    except (json.JSONDecodeError, AttributeError) as exc:
        raise ValueError(f"{path}: existing artifact is not valid JSON ({exc}); remove it or "
                         f"pass --force to replace it") from None
    if not isinstance(width, int):
        raise ValueError(f"{path}: existing artifact has no integer 'feature_width'; remove "
                         f"it or pass --force to replace it")
    return width


def check_width_against(out: Path, latent_dim: int) -> None:
    """Refuse to replace an artifact in ``out`` built for another latent width."""
    width = existing_feature_width(out)
    if width is not None and width != latent_dim + ACTION_DIM:
        raise ValueError(
            f"{Path(out) / 'cqr.json'}: existing artifact has feature_width {width} (latent "
            f"width {width - ACTION_DIM}) but the policy has latent_dim {latent_dim} "
            f"(feature width {latent_dim + ACTION_DIM}); choose another --out or pass "
            f"--force to replace it")


def _fmt_interval(iv: Sequence[float]) -> str:
    return f"[{iv[0]:.3f}, {iv[1]:.3f}]"


def report_markdown(report: dict) -> str:
    """The coverage report as a short markdown page (what ``coverage.md`` holds)."""
    m = report["model"]
    lines = [
        "# CQR coverage report",
        "",
        f"Variant `{m['variant']}`, τ = {m['score_tau'] if m['score_tau'] is not None else m['taus']}, "
        f"α = {m['alpha']} (target coverage ≥ {1 - m['alpha']:.2f}), conformal offset "
        f"q = {m['offset']:.6g} (rank ⌈(n+1)(1−α)⌉ over n = {m['n_cal']} calibration rows).",
        "",
        f"D_τ: {report['d_tau']['rows']} rows from {report['d_tau']['observations']} "
        f"observations with {report['d_tau']['seeds']} noise seeds, "
        f"{report['d_tau']['episodes']} episodes (the split unit), latent width "
        f"L = {report['d_tau']['latent_dim']} (feature width "
        f"{report['d_tau']['latent_dim'] + ACTION_DIM}); collection: {report['collection']}.",
        "",
        "| split | episodes | observations | rows | coverage | Wilson 95 % (rows) | mean bound | "
        "mean target | raw f_τ coverage | per-episode coverage mean / min |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in SPLIT_NAMES:
        s = report["splits"][name]
        tgt = f"{s['mean_target']:.4g}" if "mean_target" in s else "–"
        raw = f"{s['raw_coverage']:.3f}" if "raw_coverage" in s else "–"
        lines.append(
            f"| {name} | {s['episodes']} | {s['observations']} | {s['rows']} | {s['coverage']:.3f} | "
            f"{_fmt_interval(s['coverage_wilson95'])} | {s['mean_bound']:.4g} | {tgt} | {raw} | "
            f"{s['episode_coverage_mean']:.3f} / {s['episode_coverage_min']:.3f} |")
    lines += [
        "",
        "Units: the `dis` target and bound are in the action's mixed units (metres for the "
        "translation part, radians for the rotation vector), per decision step. The Wilson "
        "interval treats rows as independent; rows of one episode are correlated (successive "
        "frames and the noise seeds of one frame), so read the per-episode figures beside it.",
        "",
        f"Command: `{report['command']}`",
        "",
    ]
    return "\n".join(lines)


def write_artifact(out: Path, model: CQR, report: dict) -> Path:
    """Write ``cqr.safetensors`` + ``cqr.json`` (the model, via ``CQR.save``) and the report
    (``coverage.json``, ``coverage.md``) into ``out``, atomically as a whole folder."""
    with atomic_folder(Path(out)) as tmp:
        model.save(tmp)
        (tmp / REPORT_JSON).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
        (tmp / REPORT_MD).write_text(report_markdown(report))
    return Path(out)


def policy_inputs(policy) -> tuple[tuple[str, ...], int | None]:
    """Cameras the policy reads and the frame size to decode to (None: native size)."""
    config = getattr(policy, "config", None)
    cameras = tuple(getattr(config, "cameras", CAMERAS))
    return cameras, getattr(config, "image_size", None)


def native_image_size(dataset: Path, camera: str) -> int:
    info = dataset / "meta" / "info.json"
    try:
        shape = json.loads(info.read_text())["features"][f"observation.images.{camera}"]["shape"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{info}: cannot read the shape of feature "
                         f"'observation.images.{camera}' ({exc!r})") from None
    return int(shape[0])


def selected_rows(demos, stride: int, max_episodes: int | None) -> np.ndarray:
    """Dataset rows used for D_τ: every ``stride``-th frame of the first ``max_episodes``."""
    keep = np.unique(demos.episode_index)[:max_episodes]
    return np.flatnonzero(np.isin(demos.episode_index, keep) & (demos.frame_index % stride == 0))


def demo_steps(demos, cameras: tuple[str, ...], stride: int, max_episodes: int | None):
    """The selected demonstration frames as :class:`DemoStep` s, in dataset order."""
    from reconvla_ur5.policy.protocol import Observation

    for i in selected_rows(demos, stride, max_episodes):
        ep, fr = int(demos.episode_index[i]), int(demos.frame_index[i])
        obs = Observation(images={c: demos.images[c][i] for c in cameras},
                          state=demos.state[i].astype(np.float64),
                          instruction=demos.tasks[int(demos.task_index[i])])
        yield DemoStep(ep, fr, obs, demos.action[i])
