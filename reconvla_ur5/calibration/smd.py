"""SMD calibration of one cell: nominal statistics from expert states, then the threshold.

μ and Σ (unbiased) come from the demonstration set's ``observation.state`` (8-D
``[x, y, z, qx, qy, qz, qw, grip]``, the quaternion sign fixed as
``conventions`` does). The halt threshold ``t_s`` is either

- ``quantile``: the γ-quantile (default 0.99) of calibration distances — the states of
  held-out demonstration episodes (μ, Σ then come from the other episodes only), of another
  demonstration set (``--calibration-dataset``), or every recorded state of a campaign
  (``--campaign``); with ``unit="episode"`` the quantile is
  taken over each calibration episode's maximum distance instead, which bounds the share of
  nominal *episodes* the gate halts (≈ 1 − γ) rather than the share of states; or
- ``youden``: the paper's sweep on a labelled campaign — for τ on a grid, ``t_s`` = τ-quantile
  of the campaign's step distances, an episode is flagged when its max distance exceeds
  ``t_s``, ``J = TPR − α·FPR`` (α = 2, failure = positive); the τ with the largest J wins.

A campaign is the folder ``reconvla-ur5 run --out DIR`` writes: ``summary.json`` (its
``episodes`` list holds one ``EpisodeResult`` per episode, with ``success``,
``halted_by_smd`` and ``episode_dir``) and, per episode, ``steps.jsonl`` (one ``StepRecord``
per decision). By default (``distances="recompute"``) each step's distance is recomputed with
the μ, Σ fitted here from the state the robot reported after the step (``reported``:
``tcp_pose_base`` + ``grip`` → the 8-D state), so the campaign may have run with any
statistics or none; ``distances="recorded"`` uses the ``smd`` values the loop recorded, which
is right only when the campaign ran with the same statistics. Episodes halted by the SMD gate
have no outcome and are left out (the report counts them): run labelled campaigns with
``smd_gate = false``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reconvla_ur5.conventions import state_from_tcp_pose
from reconvla_ur5.files import atomic_folder
from reconvla_ur5.reliability.smd import SMD, YoudenResult, smd_threshold_quantile, youden_threshold
from reconvla_ur5.reliability.split import split_by_episode


REPORT_JSON = "report.json"
REPORT_MD = "report.md"
J_CURVE_PNG = "youden_curve.png"


@dataclass(frozen=True)
class LabelledEpisodes:
    """Calibration trajectories of episode ``ids[i]``, ``failed[i]``: ``states[i]`` holds its
    states (T_i, 8), or its recorded distances (T_i, 1) when ``recorded`` is true."""

    ids: list[str]
    states: list[np.ndarray]
    failed: np.ndarray
    source: str
    excluded: dict[str, str]
    recorded: bool = False

    def distances(self, smd: SMD) -> list[np.ndarray]:
        """Per-episode distances under ``smd`` (or as recorded)."""
        if self.recorded:
            return [s[:, 0] for s in self.states]
        return [smd.score(s) for s in self.states]


DISTANCE_SOURCES = ("recompute", "recorded")


def _episode_folder(campaign: Path, entry: dict, where: str) -> Path:
    """An episode's folder: ``episode_dir`` as written (absolute, or relative to the working
    directory the run had), else relative to the campaign folder, else its last component
    under ``episodes/`` or the campaign folder (a campaign folder that was moved)."""
    raw = entry.get("episode_dir")
    if not isinstance(raw, str) or not raw:
        raise ValueError(f"{where}: field 'episode_dir' must name the episode's folder; "
                         f"got {raw!r}")
    name = Path(raw).name
    candidates = (Path(raw), campaign / raw, campaign / "episodes" / name, campaign / name)
    for cand in candidates:
        if (cand / "steps.jsonl").is_file():
            return cand
    raise ValueError(f"{where}: episode_dir {raw!r} has no steps.jsonl (looked in "
                     f"{', '.join(str(c) for c in candidates)})")


def _trace(path: Path, distances: str) -> np.ndarray:
    """One episode's states (T, 8) (``recompute``) or recorded distances (T, 1)."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{n}: not a JSON record ({exc})") from None
        if not isinstance(rec, dict):
            raise ValueError(f"{path}:{n}: expected a JSON object (a StepRecord)")
        if distances == "recorded":
            if rec.get("smd") is not None:  # fault records carry no distance
                v = rec["smd"]
                if not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise ValueError(f"{path}:{n}: field 'smd' must be a finite number; got {v!r}")
                rows.append([float(v)])
            continue
        reported = rec.get("reported")
        if reported is None:
            continue  # a fault record: the robot reported nothing
        try:
            rows.append(state_from_tcp_pose(reported["tcp_pose_base"], reported["grip"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}:{n}: field 'reported' must hold 'tcp_pose_base' (6 "
                             f"numbers) and 'grip' (a number) ({exc!s})") from None
    if not rows:
        raise ValueError(f"{path}: no step with a {'recorded smd' if distances == 'recorded' else 'reported robot state'}")
    return np.asarray(rows, dtype=np.float64)


def read_campaign(folder: Path, distances: str = "recompute") -> LabelledEpisodes:
    """Read a labelled campaign (see the module docstring) into per-episode traces.

    ``LabelledEpisodes.states[i]`` holds states (T, 8) for ``recompute`` or the recorded
    distances (T, 1) for ``recorded``. A clear ``ValueError`` naming the file and field on
    anything malformed; episodes halted by the SMD gate or without a boolean ``success`` are
    left out and listed in ``excluded``.
    """
    if distances not in DISTANCE_SOURCES:
        raise ValueError(f"--campaign-distances must be one of {', '.join(DISTANCE_SOURCES)}; "
                         f"got {distances!r}")
    folder = Path(folder)
    path = folder / "summary.json"
    if not path.is_file():
        raise ValueError(f"{path}: missing; --campaign expects the folder of "
                         f"`reconvla-ur5 run --out DIR` (summary.json + episode folders)")
    try:
        summary = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    episodes = summary.get("episodes") if isinstance(summary, dict) else None
    if not isinstance(episodes, list) or not episodes:
        raise ValueError(f"{path}: field 'episodes' must be a non-empty list of episode results")
    ids, traces, failed, excluded = [], [], [], {}
    for i, entry in enumerate(episodes):
        where = f"{path} episodes[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object (an EpisodeResult)")
        eid = str(entry.get("episode_dir") or i)
        if entry.get("halted_by_smd") is True:
            excluded[eid] = "halted by the SMD gate (no outcome)"
            continue
        success = entry.get("success")
        if not isinstance(success, bool):
            if success is None:
                excluded[eid] = "success is null (no outcome recorded)"
                continue
            raise ValueError(f"{where}: field 'success' must be true, false or null; "
                             f"got {success!r}")
        traces.append(_trace(_episode_folder(folder, entry, where) / "steps.jsonl", distances))
        ids.append(eid)
        failed.append(not success)
    if not ids:
        raise ValueError(f"{path}: no episode with an outcome (excluded: {len(excluded)})")
    return LabelledEpisodes(ids, traces, np.asarray(failed, dtype=bool), str(folder), excluded,
                            recorded=distances == "recorded")


def read_campaigns(folders: Sequence[Path], distances: str = "recompute") -> LabelledEpisodes:
    """:func:`read_campaign` of each folder, merged (``reconvla-ur5 run`` writes one task and
    condition per folder; a labelled calibration set usually spans several)."""
    parts = [read_campaign(f, distances) for f in folders]
    if len(parts) == 1:
        return parts[0]
    return LabelledEpisodes(
        ids=[f"{p.source}:{i}" for p in parts for i in p.ids],
        states=[s for p in parts for s in p.states],
        failed=np.concatenate([p.failed for p in parts]),
        source=", ".join(p.source for p in parts),
        excluded={f"{p.source}:{k}": v for p in parts for k, v in p.excluded.items()},
        recorded=distances == "recorded")


@dataclass(frozen=True)
class SMDCalibration:
    """A fitted SMD with its threshold, and the facts the report needs."""

    smd: SMD
    info: dict
    youden: YoudenResult | None = None


UNITS = ("state", "episode")


def _quantile_over(per_episode: Sequence[np.ndarray], gamma: float, unit: str) -> float:
    """γ-quantile of every state's distance (``state``, the paper's rule) or of each
    episode's maximum (``episode``: then about 1 − γ of such episodes would be halted)."""
    if unit not in UNITS:
        raise ValueError(f"--unit must be one of {', '.join(UNITS)}; got {unit!r}")
    values = (np.concatenate(per_episode) if unit == "state"
              else np.array([d.max() for d in per_episode]))
    return smd_threshold_quantile(values, gamma)


def fit_holdout_quantile(states: np.ndarray, episodes: np.ndarray, *, gamma: float = 0.99,
                         holdout: float = 0.2, ridge: float = 1e-6, seed: int = 0,
                         unit: str = "state") -> SMDCalibration:
    """μ, Σ from the non-held-out episodes; ``t_s`` = γ-quantile of the held-out states'
    distances (``unit="episode"``: of the held-out episodes' maximum distances). ``holdout``
    is the share of *episodes* held out (split by episode)."""
    if not 0.0 < holdout < 1.0:
        raise ValueError(f"--holdout must lie in (0, 1) (share of demonstration episodes held "
                         f"out for the threshold); got {holdout}")
    fit_idx, cal_idx = split_by_episode(episodes, (1.0 - holdout, holdout), seed)
    cal_eps = np.unique(episodes[cal_idx])
    return fit_quantile(states[fit_idx], [states[episodes == e] for e in cal_eps],
                        gamma=gamma, ridge=ridge, unit=unit,
                        info={"calibration": "held-out demonstration episodes",
                              "fit_episodes": np.unique(episodes[fit_idx]).tolist(),
                              "calibration_episodes": cal_eps.tolist(),
                              "holdout": float(holdout), "seed": int(seed)})


def fit_quantile(fit_states: np.ndarray, calibration: Sequence[np.ndarray], *,
                 gamma: float = 0.99, ridge: float = 1e-6, unit: str = "state",
                 info: dict | None = None) -> SMDCalibration:
    """μ, Σ from ``fit_states``; ``t_s`` = γ-quantile over the ``calibration`` episodes'
    states (each (T_i, 8)), per state or per episode maximum (``unit``)."""
    smd = SMD.fit(fit_states, ridge)
    smd.threshold = _quantile_over([smd.score(c) for c in calibration], gamma, unit)
    smd.threshold_info = {"method": "quantile", "gamma": float(gamma), "unit": unit,
                          "n_calibration_states": int(sum(len(c) for c in calibration)),
                          "n_calibration_episodes": len(calibration), **(info or {})}
    return SMDCalibration(smd, smd.threshold_info)


def fit_campaign(states: np.ndarray, campaign: LabelledEpisodes, *, method: str,
                 gamma: float = 0.99, youden_alpha: float = 2.0,
                 taus: Sequence[float] | None = None, ridge: float = 1e-6,
                 unit: str = "state") -> SMDCalibration:
    """μ, Σ from all expert ``states``; the threshold from the campaign's recorded states
    (``quantile``: γ-quantile of all step distances, or of episode maxima with
    ``unit="episode"``; ``youden``: the sweep, see module doc)."""
    smd = SMD.fit(states, ridge)
    dist = campaign.distances(smd)
    calib = np.concatenate(dist)
    base = {"calibration": f"campaign {campaign.source}", "n_calibration_states": int(calib.size),
            "campaign_distances": "recorded by the loop" if campaign.recorded else
            "recomputed from the reported robot states",
            "campaign_episodes": len(campaign.ids), "campaign_failed": int(campaign.failed.sum()),
            "campaign_excluded": campaign.excluded}
    if method == "quantile":
        smd.threshold = _quantile_over(dist, gamma, unit)
        info = {"method": "quantile", "gamma": float(gamma), "unit": unit, **base}
        smd.threshold_info = info
        return SMDCalibration(smd, info)
    if method != "youden":
        raise ValueError(f"--method must be quantile or youden; got {method!r}")
    episode_max = np.array([d.max() for d in dist])
    res = youden_threshold(episode_max, campaign.failed, calib, taus, alpha=youden_alpha)
    best = int(np.flatnonzero(res.curve.taus == res.tau)[0])
    smd.threshold = res.threshold
    info = {"method": "youden", "tau": res.tau, "t_s": res.threshold,
            "youden_alpha": float(youden_alpha), "J": float(res.curve.j[best]),
            "tpr": float(res.curve.tpr[best]), "fpr": float(res.curve.fpr[best]), **base}
    smd.threshold_info = info
    return SMDCalibration(smd, info, res)


def plot_j_curve(res: YoudenResult, alpha: float, path: Path) -> None:
    """J = TPR − α·FPR, TPR and FPR over the τ grid, the chosen τ marked; saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    c = res.curve
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(c.taus, c.j, label=f"J = TPR − {alpha:g}·FPR", color="black")
    ax.plot(c.taus, c.tpr, label="TPR (failures flagged)", color="tab:red", alpha=0.7)
    ax.plot(c.taus, c.fpr, label="FPR (successes flagged)", color="tab:blue", alpha=0.7)
    ax.axvline(res.tau, color="gray", linestyle="--",
               label=f"chosen τ = {res.tau:.3f} (t_s = {res.threshold:.3f})")
    ax.set_xlabel("τ (quantile level of calibration distances)")
    ax.set_ylabel("rate / J")
    ax.set_title("SMD threshold: Youden sweep")
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report_markdown(report: dict) -> str:
    """The SMD calibration as a short markdown page (what ``report.md`` holds)."""
    info = report["threshold_info"]
    lines = ["# SMD calibration report", "",
             f"Expert states: {report['n_fit']} states of {report['fit_episodes']} demonstration "
             f"episodes from `{report['dataset']}`; ridge λ = {report['ridge']:g}.", "",
             f"Threshold t_s = {report['threshold']:.6g} by `{info['method']}` on "
             f"{info['calibration']} ({info['n_calibration_states']} states)."]
    if info["method"] == "quantile":
        over = ("every calibration state's distance" if info["unit"] == "state"
                else "each calibration episode's maximum distance")
        lines.append(f"γ = {info['gamma']}: t_s is numpy's linear-interpolation γ-quantile of "
                     f"{over} (unit `{info['unit']}`).")
    else:
        lines.append(f"Youden sweep, α = {info['youden_alpha']:g}: chosen τ = {info['tau']:.4g}, "
                     f"J = {info['J']:.3f} (TPR {info['tpr']:.3f}, FPR {info['fpr']:.3f}) over "
                     f"{info['campaign_episodes']} labelled episodes "
                     f"({info['campaign_failed']} failed); curve: `{J_CURVE_PNG}`.")
    d = report["distances"]
    lines += ["", "| states | n | mean | median | q0.99 | max |", "|---|---|---|---|---|---|"]
    for name, s in d.items():
        lines.append(f"| {name} | {s['n']} | {s['mean']:.3f} | {s['median']:.3f} | "
                     f"{s['q99']:.3f} | {s['max']:.3f} |")
    lines += ["", "Episodes the gate would halt at this t_s (max distance above it):", ""]
    for name, h in report["would_halt"].items():
        lines.append(f"- {name}: {h['would_halt']} of {h['episodes']}"
                     + (f" ({h['share']:.1%})" if h["share"] is not None else ""))
    lines += ["", "Distances are unitless (multivariate standard deviations of the expert "
              "states).", "", f"Command: `{report['command']}`", ""]
    return "\n".join(lines)


def halt_share(per_episode: Sequence[np.ndarray], threshold: float) -> dict:
    """How many of these episodes the gate would halt (max distance above ``threshold``) —
    the per-episode reading of a per-state threshold (1 % of states above t_s can still
    halt most episodes of 100+ steps)."""
    flagged = int(sum(bool(d.max() > threshold) for d in per_episode))
    return {"episodes": len(per_episode), "would_halt": flagged,
            "share": flagged / len(per_episode) if per_episode else None}


def distance_summary(d: np.ndarray) -> dict:
    return {"n": int(d.size), "mean": float(d.mean()), "median": float(np.median(d)),
            "q99": float(np.quantile(d, 0.99)), "max": float(d.max())}


def write_artifact(out: Path, cal: SMDCalibration, report: dict,
                   youden_alpha: float | None = None) -> Path:
    """Write ``smd.safetensors`` + ``smd.json`` (μ, Cholesky factor, threshold and its
    ``threshold_info``), ``report.json``/``report.md`` and, for Youden, ``youden_curve.png``
    into ``out``, atomically as a whole folder."""
    with atomic_folder(Path(out)) as tmp:
        cal.smd.save(tmp)
        if cal.youden is not None:
            plot_j_curve(cal.youden, youden_alpha, tmp / J_CURVE_PNG)
            c = cal.youden.curve
            report = {**report, "youden_curve": {k: getattr(c, k).tolist()
                                                 for k in ("taus", "thresholds", "tpr", "fpr",
                                                           "j")}}
        (tmp / REPORT_JSON).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
        (tmp / REPORT_MD).write_text(report_markdown(report))
    return Path(out)
