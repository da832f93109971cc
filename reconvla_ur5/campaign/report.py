"""``reconvla-ur5 report DIR``: markdown + CSV tables and PNG plots of a campaign, computed
from its per-trial data (:mod:`reconvla_ur5.campaign.results`) — a campaign folder or the
shipped ``docs/results/<campaign>/`` — which it also writes, so a reader can recompute all.

::

    reconvla-ur5 report out/selection                          # → out/selection/report/
    reconvla-ur5 report out/threshold --holdout out/uncertainty --out docs/results/threshold
    reconvla-ur5 report docs/results/threshold                 # rebuilt from the shipped files

Tables (which ones: the spec's ``tables``, or ``--tables``). Modes, gate and safety settings
of one task × condition run paired trials (``campaign.spec.trial_seed``), so every
comparison is paired: trial i of a mode against trial i of ``default``.

- ``success``: successes / trials per task and mode, 95 % Wilson interval, the difference to
  ``default`` with the discordant pairs and the exact McNemar p per task; the ``all tasks``
  row's p is the exact stratified test over tasks (matched-pairs CMH, exact);
  ``success_bars.png``.
- ``metrics``: per score (SMD, CQR, extra CQR variants, A-PI, A-VI, A-AI) and per aggregation
  the spec declared before the run (``aggregations``): |ρ|, A12, d, AUC each with its 95 %
  bootstrap interval, and Cohen's d. ``d`` is the paper's ``2|A12 − 0.5|`` — the magnitude
  of Cliff's delta (the paper calls it Cohen's d); Cohen's d (pooled SD, failure minus
  success) is its own column; AUC takes failure as the positive class. Undeclared
  aggregations follow as labelled extras. ``score_distributions.png``, ``smd_traces.png``.
- ``threshold``: the Youden sweep of the SMD threshold over the campaign's step distances
  (J = TPR − 2·FPR) — in sample — then the chosen t_s and the artifact's threshold judged on
  the ``--holdout`` campaign's trials (other seeds): TPR, FPR and success cost, each with its
  Wilson interval; ``j_curve.png``.
- ``shift``: success per task × condition × mode, paired against ``default``.
- ``coverage``: the executed candidate's CQR bound against the scripted expert's label in
  closed loop, per condition and mode: empirical coverage and mean bound with 95 % intervals
  clustered by episode, next to the nominal 1 − α.
- ``edge``: protective stops, proactive SMD halts (halted before any protective stop) and the
  Pinocchio zone at each halt, per SMD-gate setting; gate on vs off paired (exact McNemar).
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from reconvla_ur5.campaign.results import (
    TRIALS_JSONL,
    Results,
    load_results,
    write_results,
)
from reconvla_ur5.campaign.spec import DEFAULT_AGGREGATIONS, TABLES
from reconvla_ur5.files import atomic_folder
from reconvla_ur5.reliability.metrics import (
    AGGREGATIONS,
    clustered_mean_interval,
    episode_metrics,
    mcnemar_exact_p,
    metric_intervals,
    paired_counts,
    stratified_mcnemar_exact_p,
    wilson_interval,
)

BASELINE_MODE = "default"
# The paper's task numbering (Task 1..4, then the edge variant); other tasks sort after, by name.
TASK_ORDER = ("wipes_near_red_cup", "red_container_near_blue_bin", "tissue_box_farther_from_orange_cup",
              "yellow_box_between_cubes", "wipes_near_red_cup_edge")
CONDITION_ORDER = ("standard", "lighting", "camera", "clutter")
YOUDEN_ALPHA = 2.0
BOOT_RESAMPLES, BOOT_SEED = 2000, 0  # bootstrap of the metric intervals: fixed, so a report is reproducible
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


def _rate(rows, outcome=lambda r: bool(r.get("success"))) -> tuple[int, int, float, float, float]:
    n = len(rows)
    k = sum(outcome(r) for r in rows)
    lo, hi = wilson_interval(k, n)
    return k, n, k / n, lo, hi


# ------------------------------------------------------------------------------ pairing
def pairs(rows_a: list[dict], rows_b: list[dict], outcome=lambda r: bool(r.get("success"))):
    """Trial i of ``rows_a`` against trial i of ``rows_b`` (one task × condition): the two
    outcome vectors over the trials both have, or ``None`` when their seeds differ (an
    unpaired campaign, run before seeds were paired)."""
    a = {r["trial"]: r for r in rows_a}
    b = {r["trial"]: r for r in rows_b}
    common = sorted(set(a) & set(b))
    if not common or any(a[i].get("seed") != b[i].get("seed") for i in common):
        return None
    return [outcome(a[i]) for i in common], [outcome(b[i]) for i in common]


def paired_test(strata: list[tuple[list[dict], list[dict]]], outcome=lambda r: bool(r.get("success"))):
    """``(n_pairs, a_only, b_only, p)``: the discordant pairs summed over the strata (tasks)
    and the exact McNemar p (one stratum) or the exact stratified test (several); ``None``
    when some stratum is unpaired."""
    counts = []
    for rows_a, rows_b in strata:
        pr = pairs(rows_a, rows_b, outcome)
        if pr is None:
            return None
        counts.append(paired_counts(*pr))
    n = sum(sum(c) for c in counts)
    b, c = sum(x[1] for x in counts), sum(x[2] for x in counts)
    p = mcnemar_exact_p(b, c) if len(counts) == 1 else stratified_mcnemar_exact_p([(x[1], x[2]) for x in counts])
    return n, b, c, p


# ------------------------------------------------------------------------------ tables
PAIRED_COLUMNS = ["diff_to_default", "pairs", "mode_only", "default_only", "paired_exact_p"]


def _versus_default(strata, mode: str) -> list:
    """The paired columns of a mode against ``default`` over ``strata`` [(mode rows, default
    rows)] — blanks for ``default`` itself or without a paired counterpart."""
    if mode == BASELINE_MODE or not strata or any(b is None for _, b in strata):
        return [None] * len(PAIRED_COLUMNS)
    diff = _rate([r for a, _ in strata for r in a])[2] - _rate([r for _, b in strata for r in b])[2]
    test = paired_test(strata)
    return [diff, *(test if test is not None else (None,) * 4)]


def success_table(rows: list[dict]):
    """Rows ``[task, condition, gate, safety, mode, successes, n, rate, lo, hi, Δ default, pairs,
    mode only, default only, p]``, one per cell, then an ``all tasks`` row per (condition,
    gate, safety, mode) whose p is stratified by task."""
    header = ["task", "condition", "smd_gate", "safety", "mode", "successes", "n", "rate", "wilson_lo",
              "wilson_hi", *PAIRED_COLUMNS]
    key = lambda r: (r["task"], r["condition"], _gate(r), r.get("safety_mode"), r["mode"])
    cells = _group(rows, key)
    tasks = _tasks(rows)
    table = []
    for t in tasks:
        for k in sorted((k for k in cells if k[0] == t), key=lambda k: (k[1], k[2], str(k[3]), _mode_order(k[4]))):
            table.append([*k, *_rate(cells[k]), *_versus_default([(cells[k], cells.get(k[:4] + (BASELINE_MODE,)))],
                                                                 k[4])])
    if len(tasks) > 1:
        pooled = sorted({k[1:] for k in cells}, key=lambda k: (k[0], k[1], str(k[2]), _mode_order(k[3])))
        for k in pooled:
            mine = [t for t in tasks if (t, *k) in cells]
            strata = [(cells[(t, *k)], cells.get((t, *k[:3], BASELINE_MODE))) for t in mine]
            table.append(["all tasks", *k, *_rate([r for a, _ in strata for r in a]), *_versus_default(strata, k[3])])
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


def score_vectors(rows: list[dict], key: str, aggregation: str) -> tuple[np.ndarray, np.ndarray]:
    """``(scores, success)`` of the labelled trials that have the score."""
    vals = [((r["scores"].get(key) or {}).get(aggregation), r["success"]) for r in labelled(rows)]
    vals = [(v, s) for v, s in vals if v is not None]
    return np.array([v for v, _ in vals], dtype=float), np.array([s for _, s in vals], dtype=bool)


METRIC_COLUMNS = (("abs_spearman_rho", "abs_spearman"), ("A12", "a12"), ("d_cliff_magnitude", "cliff_delta"),
                  ("AUC_failure_positive", "auroc"))


def metrics_table(rows: list[dict], aggregation: str, declared: bool = True):
    """One row per score: n_success, n_failure, then |ρ|, A12, d (Cliff's delta magnitude) and
    AUC (failure positive), each with its 95 % bootstrap interval (episodes resampled,
    successes and failures apart), and Cohen's d — ``n/a`` where the score or one outcome is
    missing. ``declared``: the aggregation was declared in the spec (else: an extra)."""
    header = ["method", "aggregation", "declared", "n_success", "n_failure"]
    for name, _ in METRIC_COLUMNS:
        header += [name, f"{name}_lo", f"{name}_hi"]
    header.append("cohens_d_pooled")
    table = []
    for key, label in _score_names(rows):
        x, ok = score_vectors(rows, key, aggregation)
        n_s, n_f = int(ok.sum()), int((~ok).sum())
        line = [label, aggregation, "yes" if declared else "extra", n_s, n_f]
        if n_s == 0 or n_f == 0:
            table.append(line + [None] * (3 * len(METRIC_COLUMNS) + 1))
            continue
        m = episode_metrics(x, ok)
        m["abs_spearman"] = abs(m["spearman"]) if math.isfinite(m["spearman"]) else None
        try:
            ci = metric_intervals(x, ok, n_resamples=BOOT_RESAMPLES, seed=BOOT_SEED)
        except ValueError:  # constant scores: no interval (and ρ undefined)
            ci = {k: (None, None) for _, k in METRIC_COLUMNS}
        for _, k in METRIC_COLUMNS:
            line += [m[k], *ci[k]]
        table.append(line + [m["cohens_d"]])
    return header, table


def _episode_max(row) -> float | None:
    return (row.get("scores", {}).get("smd") or {}).get("max")


def _judged(rows: list[dict], threshold: float, label: str) -> list:
    """A threshold judged on ``rows``: TPR (failures flagged), FPR (successes flagged) and the
    success cost (successes a gate at it would have halted, of all trials), Wilson intervals."""
    lab = [r for r in labelled(rows) if _episode_max(r) is not None]
    fail = [r for r in lab if not r["success"]]
    ok = [r for r in lab if r["success"]]
    flagged = lambda r: _episode_max(r) > threshold
    tp, fp = sum(map(flagged, fail)), sum(map(flagged, ok))
    n = len(lab)
    line = [label, threshold, n, len(fail), len(ok)]
    for k, m in ((tp, len(fail)), (fp, len(ok)), (fp, n)):
        line += [k / m, *wilson_interval(k, m)] if m else [None, None, None]
    return line


THRESHOLD_HEADER = ["threshold", "t_s", "n", "failures", "successes", "TPR", "TPR_lo", "TPR_hi", "FPR", "FPR_lo",
                    "FPR_hi", "success_cost", "cost_lo", "cost_hi"]


def threshold_analysis(rows: list[dict], artifact_threshold: float | None, holdout: list[dict] | None = None):
    """The Youden sweep on the campaign's recorded SMD traces (in sample), then the chosen
    threshold and the artifact's judged on the campaign itself and on ``holdout`` (another
    campaign's trials). ``(result, rows)``; ``(None, [])`` when the campaign lacks an outcome."""
    from reconvla_ur5.reliability.smd import youden_threshold

    lab = [r for r in labelled(rows) if r.get("smd_trace")]
    if not lab or all(r["success"] for r in lab) or not any(r["success"] for r in lab):
        return None, []
    traces = [np.asarray(r["smd_trace"], dtype=float) for r in lab]
    failed = np.array([not r["success"] for r in lab])
    res = youden_threshold(np.array([t.max() for t in traces]), failed, np.concatenate(traces), alpha=YOUDEN_ALPHA)
    out = [_judged(rows, res.threshold, "Youden t_s, in sample (chosen on these trials)")]
    if artifact_threshold is not None:
        out.append(_judged(rows, artifact_threshold, "artifact threshold, on these trials"))
    if holdout:
        out.append(_judged(holdout, res.threshold, "Youden t_s, out of sample (holdout)"))
        if artifact_threshold is not None:
            out.append(_judged(holdout, artifact_threshold, "artifact threshold, out of sample (holdout)"))
    return res, out


def shift_table(rows: list[dict]):
    """Task × condition rows (and ``all tasks`` per condition), one column group per mode:
    rate [Wilson], then paired against ``default`` as in :func:`success_table`."""
    modes = sorted({r["mode"] for r in rows}, key=_mode_order)
    cols = ["successes", "n", "rate", "wilson_lo", "wilson_hi", *PAIRED_COLUMNS]
    header = ["task", "condition"] + [f"{m}_{c}" for m in modes for c in cols]
    cells = _group(rows, lambda r: (r["task"], r["condition"], r["mode"]))
    tasks = _tasks(rows)
    conds = sorted({r["condition"] for r in rows},
                   key=lambda c: (CONDITION_ORDER.index(c) if c in CONDITION_ORDER else 99, c))
    table = []
    for task in tasks + (["all tasks"] if len(tasks) > 1 else []):
        for cond in conds:
            mine = tasks if task == "all tasks" else [task]
            line = [task, cond]
            for m in modes:
                strata = [(cells[(t, cond, m)], cells.get((t, cond, BASELINE_MODE))) for t in mine
                          if (t, cond, m) in cells]
                line += ([*_rate([r for a, _ in strata for r in a]), *_versus_default(strata, m)] if strata
                         else [None] * len(cols))
            table.append(line)
    return header, table


def coverage_table(rows: list[dict], nominal: float | None):
    """Per condition × mode: episodes and decisions with an expert label, the executed
    candidate's empirical coverage and its mean CQR bound (the one-sided interval's width),
    each with a 95 % interval clustered by episode; the mean true error beside them."""
    header = ["condition", "mode", "episodes", "decisions", "coverage", "coverage_lo", "coverage_hi", "nominal",
              "mean_bound", "bound_lo", "bound_hi", "mean_error"]
    usable = [r for r in rows if (r.get("coverage") or {}).get("decisions")]
    groups = _group(usable, lambda r: (r["condition"], r["mode"]))
    table = []
    for cond, mode in sorted(groups, key=lambda k: (CONDITION_ORDER.index(k[0]) if k[0] in CONDITION_ORDER else 99,
                                                     k[0], _mode_order(k[1]))):
        g = groups[(cond, mode)]
        n = np.array([r["coverage"]["decisions"] for r in g])
        line = [cond, mode, len(g), int(n.sum())]
        for key in ("covered", "bound_sum"):
            # The clustered mean depends on each episode's sum and count only: each episode's
            # decisions are represented by its mean, repeated (exactly the same estimator).
            per = np.array([r["coverage"][key] for r in g], dtype=float) / n
            values, clusters = np.repeat(per, n), np.repeat(np.arange(len(g)), n)
            if len(g) >= 2:
                mean, lo, hi = clustered_mean_interval(values, clusters)
            else:
                mean, lo, hi = float(values.mean()), None, None
            line += [mean, lo, hi] + ([nominal] if key == "covered" else [])
        line.append(float(sum(r["coverage"]["error_sum"] for r in g) / n.sum()))
        table.append(line)
    return header, table


def edge_table(rows: list[dict]):
    """Per SMD-gate setting: protective stops (gate on: paired exact McNemar p against gate
    off), proactive halts (SMD halt, no protective stop), missed detections (gate on and a
    protective stop), zones at the halts."""
    header = ["setting", "n", "protective_stops", "ps_wilson_lo", "ps_wilson_hi", "ps_paired_exact_p_vs_no_gate",
              "proactive_smd_halts", "halt_wilson_lo", "halt_wilson_hi", "missed_detections", "zone_at_halt",
              "successes"]
    table = []
    groups = _group(rows, _gate)
    stop = lambda r: bool(r.get("protective_stop"))
    for gate, group in sorted(groups.items(), key=lambda kv: kv[0] == "SMD gate"):
        ps = sum(map(stop, group))
        n = len(group)
        p_vs = None
        if gate == "SMD gate" and "no SMD gate" in groups:
            on = _group(group, lambda r: (r["task"], r["condition"], r["mode"]))
            off = _group(groups["no SMD gate"], lambda r: (r["task"], r["condition"], r["mode"]))
            test = paired_test([(on[k], off[k]) for k in sorted(on) if k in off], stop) if set(on) & set(off) else None
            p_vs = test[3] if test is not None else None
        halts = sum(bool(r["halted_by_smd"]) and not stop(r) for r in group)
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
            err[0].append(max(p - lo, 0.0))  # Wilson's bound at 0 or n successes can miss p by rounding
            err[1].append(max(hi - p, 0.0))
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


def plot_smd_traces(rows: list[dict], threshold: float | None, path: Path) -> bool:
    """The SMD trace of one success and one failure (the first of each), threshold dashed."""
    lab = [r for r in (labelled(rows) or rows) if r.get("smd_trace")]
    picks = [next((r for r in lab if r.get("success") is s), None) for s in (True, False)]
    if not any(picks):
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    for r, colour, tag in zip(picks, ("tab:green", "tab:red"), ("success", "failure")):
        if r is not None:
            tr = np.asarray(r["smd_trace"], dtype=float)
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
            return f"{v:.2g}" if name.endswith("_p") or "_p_" in name else _fmt(v)
        return "n/a" if v is None else v
    return _md_table(header, [[cell(h, v) for h, v in zip(header, r)] for r in table]), _csv(header, table)


def build_report(folder: Path, out: Path | None = None, tables: tuple[str, ...] | None = None,
                 holdout: Path | None = None) -> Path:
    """Write ``report.md``, one CSV per table, the PNG plots and the per-trial data
    (``campaign.json``, ``trials.jsonl``) to ``out`` (default ``FOLDER/report``; a shipped
    folder is rebuilt in place), atomically; returns the folder. ``holdout``: the campaign
    (folder or shipped) whose trials judge the threshold out of sample (default: the spec's
    ``holdout`` campaign beside this one, when it is there)."""
    folder = Path(folder)
    tables = tuple(tables) if tables else None
    if tables:
        bad = [t for t in tables if t not in TABLES]
        if bad:
            raise ValueError(f"--tables: unknown {bad}; expected some of {TABLES}")
    data = load_results(folder, tables)
    shipped = (folder / TRIALS_JSONL).is_file()
    return write_report(data, out if out is not None else folder if shipped else folder / "report", tables,
                        _holdout(folder, data, holdout))


def _holdout(folder: Path, data: Results, holdout: Path | None) -> Results | None:
    if holdout is not None:
        return load_results(holdout, ("success",))
    name = data.spec.get("holdout")
    if not name:
        return None
    for candidate in (folder.parent / name, folder.parent.parent / name):
        if (candidate / TRIALS_JSONL).is_file() or (candidate / "campaign.json").is_file():
            if candidate.resolve() != folder.resolve():
                return load_results(candidate, ("success",))
    return None


def write_report(data: Results, out: Path, tables: tuple[str, ...] | None = None,
                 holdout: Results | None = None) -> Path:
    """The report of ``data`` into ``out`` (see :func:`build_report`)."""
    meta, rows, spec = data.meta, data.rows, data.spec
    tables = tuple(tables or spec.get("tables") or ("success",))
    declared = tuple(spec.get("aggregations") or ([spec["aggregation"]] if "aggregation" in spec
                                                   else DEFAULT_AGGREGATIONS))
    prov = meta.get("provenance", {})
    out = Path(out)
    per_cell = Counter(r["cell"] for r in rows)
    wall = [r.get("wall_s") for r in rows if r.get("wall_s") is not None]
    md = [f"# Campaign `{meta['name']}` ({meta['experiment']})", ""]
    if spec.get("description"):
        md += [spec["description"], ""]
    paired = all(pairs(a, b) is not None for a, b in _mode_pairs(rows))
    md += ["## Sample sizes, seeds, artifacts", "",
           f"- per-trial data: `{TRIALS_JSONL}` and `campaign.json` beside this report (read from `{data.source}`); "
           f"`reconvla-ur5 report` on this folder rebuilds every table",
           f"- spec: `{spec.get('source')}`; config: `{meta.get('config')}`",
           f"- trials: {len(rows)} in {len(per_cell)} cells; per cell {min(per_cell.values())}–"
           f"{max(per_cell.values())} (spec: {spec.get('trials')} per cell)",
           f"- seeds: campaign seed {spec.get('seed')}; trial seed = sha256(\"seed/task/condition/index\")[:4] & "
           f"0x7fffffff (`reconvla_ur5.campaign.spec.trial_seed`): "
           + ("trial i of every mode and gate setting of a task × condition is the same scene and noise seed "
              "(paired)" if paired else "**the cells' seeds differ: comparisons are unpaired (no paired test)**")
           + f"; K = {meta.get('k')}",
           f"- code: {', '.join(sorted({r.get('code') or 'not recorded' for r in meta.get('runs', []) if r.get('pending')}))}"
           f" (the checkout's commit at each run that ran trials)",
           f"- policy: {prov.get('policy', {}).get('kind')} `{prov.get('policy', {}).get('checkpoint')}` "
           + ", ".join(f"{name} sha256 {digest}" for name, digest in (prov.get('policy', {}).get('sha256') or {}).items()),
           f"- CQR: `{prov.get('cqr', {}).get('folder')}` sha256 {prov.get('cqr', {}).get('sha256')}",
           f"- SMD: `{prov.get('smd', {}).get('folder')}` sha256 {prov.get('smd', {}).get('sha256')}; "
           f"threshold {_fmt(meta.get('smd_threshold'))}",
           f"- baselines A-PI / A-VI / A-AI over: {spec.get('baseline_dims', 'all')} action dimensions"
           + (" (the 6 pose deltas; the gripper left out as DIS does)" if spec.get("baseline_dims") == "pose"
              else " (all 7, the gripper included)")]
    for name, s in prov.get("scorers", {}).items():
        md.append(f"- extra CQR scorer `{name}`: `{s['folder']}` sha256 {s['sha256']}")
    if wall:
        md.append(f"- wall time per trial: mean {np.mean(wall):.1f} s, max {np.max(wall):.1f} s "
                  f"({len(meta.get('runs', []))} run(s); interrupted and re-run: "
                  f"{sum(len(r.get('interrupted', [])) for r in meta.get('runs', []))})")
    ends = Counter(_end_rule(r) for r in rows)
    md.append("- end reasons: " + ", ".join(f"{k} {v}" for k, v in ends.most_common()))
    md.append("")
    files: dict[str, str] = {}
    plots = []
    with atomic_folder(out) as tmp:
        if "success" in tables:
            h, t = success_table(rows)
            m, c = _render(h, t)
            md += ["## Success (95 % Wilson interval; paired against `default`)", "",
                   "`mode_only` / `default_only`: pairs (same task, condition and trial seed) where only this mode / "
                   "only default succeeded; `paired_exact_p`: exact McNemar test per task, and for `all tasks` the "
                   "exact stratified test over tasks (the matched-pairs Cochran–Mantel–Haenszel test, exact).", "",
                   m, ""]
            files["success.csv"] = c
            plot_success_bars(rows, tmp / "success_bars.png")
            plots.append("success_bars.png")
        if "metrics" in tables:
            h, t = [], []
            for a in declared:
                h, part = metrics_table(rows, a, declared=True)
                t += part
            m = _render(h, t)[0]
            extras = [a for a in AGGREGATIONS if a not in declared]
            tx = [line for a in extras for line in metrics_table(rows, a, declared=False)[1]]
            md += [f"## Uncertainty scores vs task success (declared before the run: {', '.join(declared)} over the "
                   "episode)", "",
                   "`d_cliff_magnitude` is the paper's d = 2|A12 − 0.5|, the magnitude of Cliff's delta (the paper "
                   "calls it Cohen's d); `cohens_d_pooled` is Cohen's d with the pooled SD (failure − success); "
                   "AUC takes failure as the positive class; A12 = P(score_success > score_failure), low is good; "
                   f"`_lo` / `_hi`: 95 % bootstrap intervals ({BOOT_RESAMPLES} resamples of the episodes, successes "
                   f"and failures apart). Trials halted by the SMD gate have no outcome and are left out "
                   f"({len(rows) - len(labelled(rows))} here). Token-based metrics (TB-*) do not exist for a "
                   "flow-matching policy: not applicable.", "", m, ""]
            if tx:
                md += [f"Extra, not declared in the spec ({', '.join(extras)}; also in `metrics.csv`, `declared` = "
                       "extra) — not used for any verdict:", "", _render(h, tx)[0], ""]
            files["metrics.csv"] = _render(h, t + tx)[1]
            plot_score_distributions(rows, declared[0], tmp / "score_distributions.png")
            plots.append("score_distributions.png")
            if plot_smd_traces(rows, meta.get("smd_threshold"), tmp / "smd_traces.png"):
                plots.append("smd_traces.png")
        if "threshold" in tables:
            from reconvla_ur5.calibration.smd import plot_j_curve

            res, t = threshold_analysis(rows, meta.get("smd_threshold"), holdout.rows if holdout else None)
            md += ["## SMD threshold (Youden sweep, J = TPR − 2·FPR, failure positive; judged out of sample)", ""]
            if res is None:
                md += ["n/a: the campaign needs both successful and failed trials with an outcome.", ""]
            else:
                m, c = _render(THRESHOLD_HEADER, t)
                md += [f"Chosen on this campaign's labelled trials (every recorded step's distance as the calibration "
                       f"set): τ = {res.tau:.3f}, t_s = {res.threshold:.3f}. A trial is flagged when its maximum SMD "
                       f"exceeds the threshold; TPR = flagged failures, FPR = flagged successes, `success_cost` = "
                       f"successes a gate would have halted, of all trials; 95 % Wilson intervals. Out of sample: "
                       + (f"the trials of `{holdout.source}` (campaign `{holdout.meta.get('name')}`, seed "
                          f"{holdout.spec.get('seed')})." if holdout else
                          "**no holdout campaign given (`--holdout` or the spec's `holdout`): in-sample only.**"),
                       "", m, ""]
                files["threshold.csv"] = c
                plot_j_curve(res, YOUDEN_ALPHA, tmp / "j_curve.png")
                plots.append("j_curve.png")
                if plot_smd_traces(rows, res.threshold, tmp / "smd_traces_youden.png"):
                    plots.append("smd_traces_youden.png")
        if "shift" in tables:
            h, t = shift_table(rows)
            m, c = _render(h, t)
            md += ["## Distribution shift: success per task × condition × mode (95 % Wilson; paired against "
                   "`default`)", "", m, ""]
            files["shift.csv"] = c
        if "coverage" in tables:
            nominal = prov.get("cqr", {}).get("nominal_coverage")
            h, t = coverage_table(rows, nominal)
            m, c = _render(h, t)
            md += ["## CQR coverage in closed loop (scripted-expert labels; intervals clustered by episode)", "",
                   "At every decision the scripted expert, given the privileged state, says what it would command; "
                   "the executed candidate is covered when its true error (the CQR variant's target, DIS: "
                   "‖â[:6] − a_gt[:6]‖) is at most its calibrated bound. Split conformal promises the nominal "
                   "coverage only for exchangeable data: closed-loop states the policy visits, shifted conditions "
                   "and a candidate chosen *for* its low bound (cqr mode) break it. `mean` executes no single "
                   "candidate: not scored.", "", m if t else "n/a: no trial carries expert labels.", ""]
            files["coverage.csv"] = c
        if "edge" in tables:
            h, t = edge_table(rows)
            m, c = _render(h, t)
            md += ["## Workspace edge", "", "Proactive SMD halt: the gate halted the trial before any protective "
                   "stop; a protective stop with the gate on is a missed detection. `zone_at_halt`: the safety "
                   "layer's Pinocchio zone (reach / joint margin / manipulability) at the halting step. Gate on vs "
                   "off: the same seeds, paired.", "", m, ""]
            files["edge.csv"] = c
        md += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
        for name, text in files.items():
            (tmp / name).write_text(text)
        (tmp / "report.md").write_text("\n".join(md))
        write_results(tmp, data)
    return out


def _mode_pairs(rows):
    """(mode rows, default rows) of every task × condition × gate × safety × mode cell."""
    cells = _group(rows, lambda r: (r["task"], r["condition"], _gate(r), r.get("safety_mode"), r["mode"]))
    return [(v, cells[k[:4] + (BASELINE_MODE,)]) for k, v in cells.items()
            if k[4] != BASELINE_MODE and k[:4] + (BASELINE_MODE,) in cells]


def _end_rule(row) -> str:
    """The rule that ended a trial, for the end-reason counts (``success``, ``max_steps``,
    ``protective_stop``, ``halted_by_smd``, ...)."""
    reason = str(row.get("end_reason") or "")
    return reason.split(":")[0].split(" (")[0].split(" [")[0].split(";")[0] or "unknown"
