"""``reconvla-ur5 report DIR``: markdown + CSV tables and PNG plots of a campaign folder.

::

    reconvla-ur5 report out/selection                 # → out/selection/report/
    reconvla-ur5 report out/uncertainty --tables success,metrics,threshold --out docs/results/unc

Tables (the paper's layout; which ones come from the spec's ``tables``, or ``--tables``):

- ``success``: successes / trials per task and mode with the 95 % Wilson interval and the
  difference to ``default`` (same task, condition, gate, safety mode); ``success_bars.png``.
- ``metrics``: per score (SMD, CQR, the extra CQR variants, A-PI, A-VI, A-AI), aggregated per
  episode by the spec's ``aggregation``: |ρ|, A12, d, Cohen's d, AUC. ``d`` is the paper's
  ``2|A12 − 0.5|`` — the magnitude of Cliff's delta (the paper calls it Cohen's d); Cohen's d
  (pooled SD, failure minus success) is its own column; AUC takes failure as the positive
  class. ``score_distributions.png`` (histogram + KDE per method), ``smd_traces.png``.
- ``threshold``: the Youden sweep of the SMD threshold over the campaign's own step
  distances (J = TPR − 2·FPR), the chosen τ and t_s, and what gating at t_s (and at the
  artifact's threshold) costs in success; ``j_curve.png``.
- ``shift``: success per task × condition × mode.
- ``edge``: protective stops, proactive SMD halts (halted before any protective stop) and the
  Pinocchio zone at each halt, per SMD-gate setting.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from reconvla_ur5.campaign.spec import TABLES
from reconvla_ur5.campaign.store import CampaignStore
from reconvla_ur5.files import atomic_folder
from reconvla_ur5.reliability.metrics import (AGGREGATIONS, auroc_interval, episode_metrics, fisher_exact_p,
                                              wilson_interval)

BASELINE_MODE = "default"
# The paper's task numbering (Task 1..4, then the edge variant); other tasks sort after, by name.
TASK_ORDER = ("wipes_near_red_cup", "red_container_near_blue_bin", "tissue_box_farther_from_orange_cup",
              "yellow_box_between_cubes", "wipes_near_red_cup_edge")
YOUDEN_ALPHA = 2.0
AUC_RESAMPLES, AUC_SEED = 2000, 0  # bootstrap of the AUC intervals: fixed, so a report is reproducible
# Score keys of a results row → the name printed, in the paper's order (extra CQR scorers follow CQR).
LOOP_SCORES = (("smd", "SMD"), ("cqr_chosen", "CQR (DIS, executed candidate)"))
INSTABILITY = (("A-PI", "A-PI"), ("A-VI", "A-VI"), ("A-AI", "A-AI"))


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def _md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _csv(header: list[str], rows: list[list]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _gate(row) -> str:
    return "SMD gate" if row.get("smd_gate") else "no SMD gate"


def _group(rows, keyfn) -> dict:
    out = defaultdict(list)
    for r in rows:
        out[keyfn(r)].append(r)
    return out


def _rate(rows) -> tuple[int, int, float, float, float]:
    n = len(rows)
    k = sum(bool(r.get("success")) for r in rows)
    lo, hi = wilson_interval(k, n)
    return k, n, k / n, lo, hi


def _versus_default(rows, base_rows, mode: str) -> tuple[float | None, float | None]:
    """(rate − the default mode's rate, two-sided Fisher exact p of the two) — ``None`` for the
    default mode itself or a cell without a default counterpart."""
    if base_rows is None or mode == BASELINE_MODE:
        return None, None
    (s, n, p, _, _), (bs, bn, bp, _, _) = _rate(rows), _rate(base_rows)
    return p - bp, fisher_exact_p(s, n, bs, bn)


# ------------------------------------------------------------------------------ tables
def success_table(rows: list[dict]):
    """Rows ``[task, condition, gate, safety, mode, successes, n, rate, lo, hi, Δ default, Fisher p]``,
    one per cell, then an ``all tasks`` row per (condition, gate, safety, mode)."""
    header = ["task", "condition", "smd_gate", "safety", "mode", "successes", "n", "rate", "wilson_lo",
              "wilson_hi", "diff_to_default", "fisher_p_vs_default"]
    key = lambda r: (r["task"], r["condition"], _gate(r), r.get("safety_mode"), r["mode"])  # noqa: E731
    cells = _group(rows, key)
    tasks = _tasks(rows)
    table = []
    groups = [(t, {k: v for k, v in cells.items() if k[0] == t}) for t in tasks]
    if len(tasks) > 1:
        pooled = _group(rows, lambda r: ("all tasks",) + key(r)[1:])
        groups.append(("all tasks", pooled))
    for _, group in groups:
        for k in sorted(group, key=lambda k: (k[1], k[2], str(k[3]), _mode_order(k[4]))):
            base = group.get(k[:4] + (BASELINE_MODE,))
            table.append([*k[:4], k[4], *_rate(group[k]), *_versus_default(group[k], base, k[4])])
    return header, table


def _tasks(rows) -> list[str]:
    names = {r["task"] for r in rows}
    return sorted(names, key=lambda t: (TASK_ORDER.index(t) if t in TASK_ORDER else len(TASK_ORDER), t))


def _mode_order(mode: str) -> int:
    order = ("default", "random", "mean", "cqr")
    return order.index(mode) if mode in order else len(order)


def _score_names(rows: list[dict]) -> list[tuple[str, str]]:
    extra = sorted({k for r in rows for k in r.get("scores", {})} - {k for k, _ in LOOP_SCORES + INSTABILITY}
                   - {"cqr_min"})
    names = [LOOP_SCORES[0], LOOP_SCORES[1]] + [(k, f"CQR variant {k}") for k in extra] + list(INSTABILITY)
    return [(k, label) for k, label in names if any((r.get("scores", {}).get(k) or {}).get("max") is not None
                                                       for r in rows)]


def labelled(rows: list[dict]) -> list[dict]:
    """Rows with an outcome: trials halted by the SMD gate have none (they are counted apart)."""
    return [r for r in rows if not r.get("halted_by_smd") and isinstance(r.get("success"), bool)]


def metrics_table(rows: list[dict], aggregation: str):
    """One row per score: n_success, n_failure, |ρ|, A12, d (Cliff's delta magnitude),
    Cohen's d, AUC (failure positive) with its 95 % bootstrap interval (episodes resampled,
    successes and failures apart) — ``n/a`` where the score is missing or one outcome is."""
    header = ["method", "aggregation", "n_success", "n_failure", "abs_spearman_rho", "A12", "d_cliff_magnitude",
              "cohens_d_pooled", "AUC_failure_positive", "AUC_lo", "AUC_hi"]
    lab = labelled(rows)
    table = []
    for key, label in _score_names(rows):
        vals = [((r["scores"].get(key) or {}).get(aggregation), r["success"]) for r in lab]
        vals = [(v, s) for v, s in vals if v is not None]
        ok = np.array([s for _, s in vals], dtype=bool)
        x = np.array([v for v, _ in vals], dtype=float)
        n_s, n_f = int(ok.sum()), int((~ok).sum())
        if n_s == 0 or n_f == 0:
            table.append([label, aggregation, n_s, n_f] + [None] * 7)
            continue
        m = episode_metrics(x, ok)
        table.append([label, aggregation, n_s, n_f, abs(m["spearman"]) if math.isfinite(m["spearman"]) else None,
                      m["a12"], m["cliff_delta"], m["cohens_d"], m["auroc"],
                      *auroc_interval(x, ok, n_resamples=AUC_RESAMPLES, seed=AUC_SEED)])
    return header, table


def threshold_analysis(root: Path, rows: list[dict], artifact_threshold: float | None):
    """The Youden sweep on the campaign's recorded SMD traces; ``None`` when the campaign lacks
    one outcome. Returns ``(result, summary rows)``."""
    from reconvla_ur5.calibration.smd import read_campaign
    from reconvla_ur5.reliability.smd import youden_threshold

    lab = labelled(rows)
    if not lab or all(r["success"] for r in lab) or not any(r["success"] for r in lab):
        return None, []
    camp = read_campaign(root, distances="recorded")
    dist = camp.distances(None)
    episode_max = np.array([d.max() for d in dist])
    res = youden_threshold(episode_max, camp.failed, np.concatenate(dist), alpha=YOUDEN_ALPHA)
    n = len(camp.ids)
    successes = ~camp.failed
    out = [["ungated (as run)", None, None, int(successes.sum()), n, None, None, None]]
    for label, t, tau in (("Youden t_s", res.threshold, res.tau), ("artifact threshold", artifact_threshold, None)):
        if t is None:
            continue
        flagged = episode_max > t
        tpr, fpr = float(flagged[camp.failed].mean()), float(flagged[successes].mean())
        out.append([label, t, tau, int((successes & ~flagged).sum()), n, tpr, fpr, tpr - YOUDEN_ALPHA * fpr])
    return res, out


def shift_table(rows: list[dict]):
    """Task × condition rows, one column group per mode: rate [Wilson], Δ to default, Fisher p."""
    modes = sorted({r["mode"] for r in rows}, key=_mode_order)
    header = ["task", "condition"] + [f"{m}_{c}" for m in modes for c in ("successes", "n", "rate", "wilson_lo",
                                                                          "wilson_hi", "diff_to_default",
                                                                          "fisher_p_vs_default")]
    cells = _group(rows, lambda r: (r["task"], r["condition"], r["mode"]))
    conds = ("standard", "lighting", "camera", "clutter")
    order = _tasks(rows)
    keys = sorted({(r["task"], r["condition"]) for r in rows},
                  key=lambda k: (order.index(k[0]), conds.index(k[1]) if k[1] in conds else 99))
    table = []
    for task, cond in keys:
        line = [task, cond]
        base = cells.get((task, cond, BASELINE_MODE))
        for m in modes:
            c = cells.get((task, cond, m))
            line += [*_rate(c), *_versus_default(c, base, m)] if c else [None] * 7
        table.append(line)
    return header, table


def edge_table(rows: list[dict]):
    """Per SMD-gate setting: protective stops (with the gate: Fisher exact p against no gate),
    proactive halts (SMD halt, no protective stop), missed detections (gate on and a protective
    stop), zones at the halts."""
    header = ["setting", "n", "protective_stops", "ps_wilson_lo", "ps_wilson_hi", "ps_fisher_p_vs_no_gate",
              "proactive_smd_halts", "halt_wilson_lo", "halt_wilson_hi", "missed_detections", "zone_at_halt",
              "successes"]
    table = []
    groups = _group(rows, _gate)
    stops = {gate: (sum(bool(r["protective_stop"]) for r in group), len(group)) for gate, group in groups.items()}
    for gate, group in sorted(groups.items(), key=lambda kv: kv[0] == "SMD gate"):
        ps, n = stops[gate]
        p_vs = (fisher_exact_p(ps, n, *stops["no SMD gate"])
                if gate == "SMD gate" and "no SMD gate" in stops else None)
        halts = sum(bool(r["halted_by_smd"]) and not r["protective_stop"] for r in group)
        zones = Counter(r.get("halt_zone") for r in group if r.get("halted_by_smd"))
        missed = ps if gate == "SMD gate" else None
        table.append([gate, n, ps, *wilson_interval(ps, n), p_vs, halts if gate == "SMD gate" else None,
                      *(wilson_interval(halts, n) if gate == "SMD gate" else (None, None)), missed,
                      ", ".join(f"{z}: {c}" for z, c in sorted(zones.items(), key=lambda kv: str(kv[0]))) or "-",
                      sum(bool(r["success"]) for r in group)])
    return header, table


# ------------------------------------------------------------------------------- plots
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def plot_success_bars(rows: list[dict], path: Path) -> None:
    """Success rate per task and mode with Wilson 95 % error bars."""
    plt = _plt()
    tasks = _tasks(rows)
    modes = sorted({r["mode"] for r in rows}, key=_mode_order)
    cells = _group(rows, lambda r: (r["task"], r["mode"]))
    fig, ax = plt.subplots(figsize=(max(5, 1.8 * len(tasks) + 2), 4), dpi=110)
    width = 0.8 / len(modes)
    for j, m in enumerate(modes):
        xs, ps, err = [], [], [[], []]
        for i, t in enumerate(tasks):
            if (t, m) not in cells:
                continue
            _, _, p, lo, hi = _rate(cells[(t, m)])
            xs.append(i + (j - (len(modes) - 1) / 2) * width)
            ps.append(p)
            err[0].append(p - lo)
            err[1].append(hi - p)
        ax.bar(xs, ps, width, yerr=err, capsize=3, label=m)
    ax.set_xticks(range(len(tasks)), [t.replace("_", " ") for t in tasks], rotation=15, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95 % Wilson)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_score_distributions(rows: list[dict], aggregation: str, path: Path) -> None:
    """Per method: histograms of the success and failure scores, each with its Gaussian KDE."""
    from scipy.stats import gaussian_kde

    plt = _plt()
    lab = labelled(rows)
    names = _score_names(rows)
    cols = min(3, max(1, len(names)))
    nrows = max(1, math.ceil(len(names) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), dpi=100, squeeze=False)
    for ax, (key, label) in zip(axes.flat, names):
        for outcome, colour in ((True, "tab:green"), (False, "tab:red")):
            v = np.array([(r["scores"].get(key) or {}).get(aggregation) for r in lab if r["success"] is outcome
                          and (r["scores"].get(key) or {}).get(aggregation) is not None], dtype=float)
            if v.size == 0:
                continue
            tag = "success" if outcome else "failure"
            ax.hist(v, bins=15, density=True, alpha=0.35, color=colour, label=f"{tag} (n={v.size})")
            if v.size >= 2 and np.ptp(v) > 0:
                grid = np.linspace(v.min() - 0.1 * np.ptp(v), v.max() + 0.1 * np.ptp(v), 200)
                ax.plot(grid, gaussian_kde(v)(grid), color=colour)
        ax.set_title(f"{label} ({aggregation})", fontsize=9)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _smd_trace(root: Path, row: dict) -> np.ndarray:
    import json

    out = []
    with open(root / row["episode_dir"] / "steps.jsonl") as fh:
        for line in fh:
            v = json.loads(line).get("smd")
            out.append(np.nan if v is None else float(v))
    return np.asarray(out)


def plot_smd_traces(root: Path, rows: list[dict], threshold: float | None, path: Path) -> bool:
    """The SMD trace of one success and one failure (the first of each), threshold dashed."""
    lab = labelled(rows) or rows
    picks = [next((r for r in lab if r.get("success") is s), None) for s in (True, False)]
    if not any(picks):
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    for r, colour, tag in zip(picks, ("tab:green", "tab:red"), ("success", "failure")):
        if r is not None:
            tr = _smd_trace(root, r)
            ax.plot(np.arange(tr.size) * 0.1, tr, color=colour, label=f"{tag}: {r['cell']} #{r['trial']}")
    if threshold is not None:
        ax.axhline(threshold, color="black", linestyle="--", label=f"threshold {threshold:.2f}")
    ax.set_xlabel("time (s, 10 Hz decisions)")
    ax.set_ylabel("SMD")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------ report
def _render(header, table) -> tuple[str, str]:
    def cell(name, v):
        if isinstance(v, float):  # p-values span orders of magnitude: two significant digits
            return f"{v:.2g}" if "fisher_p" in name and math.isfinite(v) else _fmt(v)
        return "n/a" if v is None else v
    return _md_table(header, [[cell(h, v) for h, v in zip(header, r)] for r in table]), _csv(header, table)


def build_report(root: Path, out: Path | None = None, tables: tuple[str, ...] | None = None) -> Path:
    """Write ``report.md``, one CSV per table and the PNG plots to ``out`` (default
    ``ROOT/report``), atomically; returns the folder."""
    root = Path(root)
    store = CampaignStore(root)
    meta = store.read_campaign()
    rows = store.rows()
    if not rows:
        raise ValueError(f"{root / 'results'}: no completed trial to report")
    spec = meta.get("spec", {})
    tables = tuple(tables or spec.get("tables") or ("success",))
    bad = [t for t in tables if t not in TABLES]
    if bad:
        raise ValueError(f"--tables: unknown {bad}; expected some of {TABLES}")
    aggregation = spec.get("aggregation", "max")
    prov = meta.get("provenance", {})
    out = Path(out) if out is not None else root / "report"
    per_cell = Counter(r["cell"] for r in rows)
    wall = [r.get("wall_s") for r in rows if r.get("wall_s") is not None]
    md = [f"# Campaign `{meta['name']}` ({meta['experiment']})", ""]
    if spec.get("description"):
        md += [spec["description"], ""]
    md += ["## Sample sizes, seeds, artifacts", "",
           f"- spec: `{spec.get('source')}`; config: `{meta.get('config')}`",
           f"- trials: {len(rows)} in {len(per_cell)} cells; per cell {min(per_cell.values())}–"
           f"{max(per_cell.values())} (spec: {spec.get('trials')} per cell)",
           f"- seeds: campaign seed {spec.get('seed')}; trial seed = sha256(\"seed/cell/index\")[:4] & 0x7fffffff "
           f"(`reconvla_ur5.campaign.spec.trial_seed`); K = {meta.get('k')}",
           f"- policy: {prov.get('policy', {}).get('kind')} `{prov.get('policy', {}).get('checkpoint')}` "
           f"sha256 {prov.get('policy', {}).get('sha256')}",
           f"- CQR: `{prov.get('cqr', {}).get('folder')}` sha256 {prov.get('cqr', {}).get('sha256')}",
           f"- SMD: `{prov.get('smd', {}).get('folder')}` sha256 {prov.get('smd', {}).get('sha256')}; "
           f"threshold {_fmt(meta.get('smd_threshold'))}"]
    for name, s in prov.get("scorers", {}).items():
        md.append(f"- extra CQR scorer `{name}`: `{s['folder']}` sha256 {s['sha256']}")
    if wall:
        md.append(f"- wall time per trial: mean {np.mean(wall):.1f} s, max {np.max(wall):.1f} s "
                  f"({len(meta.get('runs', []))} run(s); interrupted and re-run: "
                  f"{sum(len(r.get('interrupted', [])) for r in meta.get('runs', []))})")
    md.append("")
    files: dict[str, str] = {}
    plots = []
    with atomic_folder(out) as tmp:
        if "success" in tables:
            h, t = success_table(rows)
            m, c = _render(h, t)
            md += ["## Success (95 % Wilson interval; difference to `default`)", "", m, ""]
            files["success.csv"] = c
            plot_success_bars(rows, tmp / "success_bars.png")
            plots.append("success_bars.png")
        if "metrics" in tables:
            h, t = metrics_table(rows, aggregation)
            m, c = _render(h, t)
            others = [a for a in AGGREGATIONS if a != aggregation]
            for a in others:
                t += metrics_table(rows, a)[1]
            c = _render(h, t)[1]
            md += [f"## Uncertainty scores vs task success (episode score = {aggregation} over the episode)", "",
                   "`d_cliff_magnitude` is the paper's d = 2|A12 − 0.5|, the magnitude of Cliff's delta (the paper "
                   "calls it Cohen's d); `cohens_d_pooled` is Cohen's d with the pooled SD (failure − success); "
                   "AUC takes failure as the positive class; A12 = P(score_success > score_failure), low is good. "
                   f"Trials halted by the SMD gate have no outcome and are left out "
                   f"({len(rows) - len(labelled(rows))} here). Token-based metrics (TB-*) do not exist for a "
                   "flow-matching policy: not applicable.", "", m, "",
                   f"The same with the other aggregations ({', '.join(others)}; also in `metrics.csv`):", "",
                   _render(h, t[len(t) // 3:])[0], ""]
            files["metrics.csv"] = c
            plot_score_distributions(rows, aggregation, tmp / "score_distributions.png")
            plots.append("score_distributions.png")
            if plot_smd_traces(root, rows, meta.get("smd_threshold"), tmp / "smd_traces.png"):
                plots.append("smd_traces.png")
        if "threshold" in tables:
            from reconvla_ur5.calibration.smd import plot_j_curve

            res, t = threshold_analysis(root, rows, meta.get("smd_threshold"))
            md += ["## SMD threshold sensitivity (Youden sweep, J = TPR − 2·FPR, failure positive)", ""]
            if res is None:
                md += ["n/a: the campaign needs both successful and failed trials with an outcome.", ""]
            else:
                h = ["threshold", "t_s", "tau", "successes_kept", "n", "TPR", "FPR", "J"]
                m, c = _render(h, t)
                md += [f"Calibration distances: every recorded step of the campaign's labelled trials; chosen "
                       f"τ = {res.tau:.3f}, t_s = {res.threshold:.3f}. `successes_kept`: trials that succeed and "
                       f"never exceed the threshold (a gated run halts the others).", "", m, ""]
                files["threshold.csv"] = c
                plot_j_curve(res, YOUDEN_ALPHA, tmp / "j_curve.png")
                plots.append("j_curve.png")
                if plot_smd_traces(root, rows, res.threshold, tmp / "smd_traces_youden.png"):
                    plots.append("smd_traces_youden.png")
        if "shift" in tables:
            h, t = shift_table(rows)
            m, c = _render(h, t)
            md += ["## Distribution shift: success per task × condition × mode (95 % Wilson)", "", m, ""]
            files["shift.csv"] = c
        if "edge" in tables:
            h, t = edge_table(rows)
            m, c = _render(h, t)
            md += ["## Workspace edge", "", "Proactive SMD halt: the gate halted the trial before any protective "
                   "stop; a protective stop with the gate on is a missed detection. `zone_at_halt`: the safety "
                   "layer's Pinocchio zone (reach / joint margin / manipulability) at the halting step.", "", m, ""]
            files["edge.csv"] = c
        md += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
        for name, text in files.items():
            (tmp / name).write_text(text)
        (tmp / "report.md").write_text("\n".join(md))
    return out
