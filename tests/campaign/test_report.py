"""``reconvla-ur5 report``: tables checked against scipy / scikit-learn on a stored campaign.

The campaign is a tiny real run on the twin (random policy, so every trial fails); outcomes
are then relabelled in the stored rows so both classes exist, as an operator's labels would."""

import csv
import json

import numpy as np
import pytest
from scipy.stats import binomtest, norm, spearmanr
from sklearn.metrics import roc_auc_score

from reconvla_ur5 import cli
from reconvla_ur5.campaign.report import metrics_table
from reconvla_ur5.campaign.store import CampaignStore
from reconvla_ur5.reliability.smd import youden_threshold


@pytest.fixture(scope="module")
def campaign(cell, helpers, tmp_path_factory):
    _, write_spec = helpers
    root = tmp_path_factory.mktemp("report")
    spec = write_spec(root / "spec.toml", cell / "sim.toml", trials=4, max_steps=6,
                      extra=f'tables = ["success", "metrics", "threshold", "shift", "edge"]\n'
                            f'[scorers]\ncqr_cos = "{cell / "cqr-cos"}"\n')
    out = root / "out"
    assert cli.main(["campaign", "--spec", str(spec), "--out", str(out), "--quiet"]) == 0
    store = CampaignStore(out)
    for path in sorted(store.results.glob("*/*.json")):
        row = json.loads(path.read_text())
        # Relabel: trials 0 and 2 of each cell (and 1 of cqr) succeed; default's trial 3 counts as
        # halted by the gate in the "warning" zone, its trial 1 as a gated protective stop.
        row["success"] = row["trial"] in (0, 2) or (row["mode"] == "cqr" and row["trial"] == 1)
        if row["mode"] == "default" and row["trial"] == 3:
            row.update(smd_gate=True, halted_by_smd=True, halt_zone="warning", success=False)
        if row["mode"] == "default" and row["trial"] == 1:
            row.update(smd_gate=True, protective_stop=True)
        path.write_text(json.dumps(row))
    store.write_summary(store.read_campaign())
    return out


def _csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_report_tables_and_plots(campaign, capsys):
    assert cli.main(["report", str(campaign)]) == 0
    rep = campaign / "report"
    assert "report.md" in capsys.readouterr().out
    for f in ("report.md", "success.csv", "metrics.csv", "threshold.csv", "shift.csv", "edge.csv", "trials.jsonl",
              "campaign.json", "success_bars.png", "score_distributions.png", "smd_traces.png", "j_curve.png"):
        assert (rep / f).is_file() and (rep / f).stat().st_size > 0, f
    rows = CampaignStore(campaign).rows()
    md = (rep / "report.md").read_text()
    assert "Cliff's delta" in md and "pooled SD" in md and "failure as the positive class" in md
    assert "campaign seed 7" in md and "sha256" in md and "per cell 4–4" in md
    assert "(paired)" in md and "6 pose deltas" in md
    # The shipped per-trial data hold no path of this machine.
    for f in ("trials.jsonl", "campaign.json", "report.md"):
        assert str(campaign.parent) not in (rep / f).read_text(), f

    # Success with Wilson intervals (scipy's) and the difference to default.
    succ = {(r["smd_gate"], r["mode"]): r for r in _csv(rep / "success.csv")}
    for (gate, mode), line in succ.items():
        group = [r for r in rows if r["mode"] == mode and ("SMD gate" if r["smd_gate"] else "no SMD gate") == gate]
        k, n = sum(r["success"] for r in group), len(group)
        ci = binomtest(k, n).proportion_ci(method="wilson")
        assert int(line["successes"]) == k and int(line["n"]) == n
        assert float(line["wilson_lo"]) == pytest.approx(ci.low) and float(line["wilson_hi"]) == pytest.approx(ci.high)
    base, cqr = succ[("no SMD gate", "default")], succ[("no SMD gate", "cqr")]
    assert float(cqr["diff_to_default"]) == pytest.approx(float(cqr["rate"]) - float(base["rate"]))
    # Paired by trial: default's trials 1 and 3 were moved to the gate group, so 0 and 2 pair.
    assert cqr["pairs"] == "2" and cqr["mode_only"] == "0" and cqr["default_only"] == "0"
    assert float(cqr["paired_exact_p"]) == 1.0 and base["paired_exact_p"] == ""

    # Metrics: halted trials left out; AUC (failure positive) and |rho| as scikit-learn / scipy give them,
    # for the declared aggregations (max, final), mean as a labelled extra.
    lab = [r for r in rows if not r["halted_by_smd"]]
    ok = np.array([r["success"] for r in lab])
    all_metrics = _csv(rep / "metrics.csv")
    assert {(m["aggregation"], m["declared"]) for m in all_metrics} == {("max", "yes"), ("final", "yes"),
                                                                         ("mean", "extra")}
    metrics = {m["method"]: m for m in all_metrics if m["aggregation"] == "max"}
    for key, label in (("smd", "SMD"), ("cqr_cos", "CQR variant cqr_cos")):
        x = np.array([r["scores"][key]["max"] for r in lab])
        m = metrics[label]
        assert int(m["n_success"]) == ok.sum() and int(m["n_failure"]) == (~ok).sum()
        assert float(m["AUC_failure_positive"]) == pytest.approx(roc_auc_score(~ok, x))
        assert float(m["abs_spearman_rho"]) == pytest.approx(abs(spearmanr(x, ok).statistic))
        for name in ("AUC_failure_positive", "A12", "d_cliff_magnitude"):
            assert float(m[f"{name}_lo"]) <= float(m[name]) <= float(m[f"{name}_hi"]), name
        # A12 and d from the raw scores by brute force over all (success, failure) pairs.
        f, s = x[~ok], x[ok]
        a12 = ((s[:, None] > f[None, :]) + 0.5 * (s[:, None] == f[None, :])).mean()
        assert float(m["A12"]) == pytest.approx(a12)
        assert float(m["d_cliff_magnitude"]) == pytest.approx(2 * abs(a12 - 0.5))
        pooled = np.sqrt(((f.size - 1) * f.var(ddof=1) + (s.size - 1) * s.var(ddof=1)) / (x.size - 2))
        assert float(m["cohens_d_pooled"]) == pytest.approx((f.mean() - s.mean()) / pooled)
    # The random policy's episodes are short: A-PI etc. exist (>= 4 executed actions).
    assert "A-PI" in metrics and metrics["A-PI"]["AUC_failure_positive"] != ""

    # Threshold: the Youden sweep over the campaign's own recorded step distances, in sample.
    traces = []
    for r in lab:
        with open(campaign / r["episode_dir"] / "steps.jsonl") as fh:
            traces.append(np.array([json.loads(line)["smd"] for line in fh], dtype=float))
    res = youden_threshold(np.array([t.max() for t in traces]), ~ok, np.concatenate(traces))
    youden = next(t for t in _csv(rep / "threshold.csv") if t["threshold"].startswith("Youden t_s, in sample"))
    assert float(youden["t_s"]) == res.threshold  # the shipped traces are exact
    flagged = np.array([t.max() > float(youden["t_s"]) for t in traces])
    assert float(youden["TPR"]) == pytest.approx(flagged[~ok].mean())
    assert float(youden["FPR"]) == pytest.approx(flagged[ok].mean())
    assert float(youden["success_cost"]) == pytest.approx((flagged & ok).sum() / ok.size)
    assert "no holdout campaign given" in md

    # Edge: protective stops and proactive halts per gate setting, the zone at the halt.
    edge = {e["setting"]: e for e in _csv(rep / "edge.csv")}
    assert edge["SMD gate"]["n"] == "2" and edge["SMD gate"]["protective_stops"] == "1"
    assert edge["SMD gate"]["proactive_smd_halts"] == "1" and edge["SMD gate"]["zone_at_halt"] == "warning: 1"
    assert edge["no SMD gate"]["protective_stops"] == "0" and edge["no SMD gate"]["n"] == "6"

    # The shipped folder alone rebuilds every table (in place), number for number.
    before = {f: (rep / f).read_text() for f in ("success.csv", "metrics.csv", "threshold.csv", "edge.csv")}
    assert cli.main(["report", str(rep)]) == 0
    assert {f: (rep / f).read_text() for f in before} == before
    # ... and a holdout (here the campaign itself) adds the out-of-sample rows with the same figures.
    assert cli.main(["report", str(rep), "--holdout", str(rep), "--out", str(campaign / "r3")]) == 0
    oos = [t for t in _csv(campaign / "r3" / "threshold.csv") if "out of sample" in t["threshold"]]
    assert oos and float(oos[0]["TPR"]) == float(youden["TPR"]) and float(oos[0]["FPR"]) == float(youden["FPR"])


def _score_rows(success_scores, failure_scores):
    return [{"scores": {"smd": {"max": float(v)}}, "success": ok, "halted_by_smd": False}
            for vals, ok in ((success_scores, True), (failure_scores, False)) for v in vals]


def test_metrics_table_known_answers():
    # By hand: successes [1, 2, 3], failures [2, 3, 3]. Pairs (s, f) with s > f: (3, 2); ties:
    # (2, 2), (3, 3), (3, 3) → A12 = (1 + 3/2) / 9 = 5/18, d = 2|5/18 − 1/2| = 4/9, AUC = 13/18.
    # Cohen's d: means 8/3 and 2, sample variances 1/3 and 1, pooled (2/3 + 2) / 4 = 2/3
    # → d = (2/3) / sqrt(2/3) = sqrt(2/3).
    header, table = metrics_table(_score_rows([1, 2, 3], [2, 3, 3]), "max")
    m = dict(zip(header, table[0]))
    assert (m["method"], m["n_success"], m["n_failure"]) == ("SMD", 3, 3)
    assert m["A12"] == pytest.approx(5 / 18) and m["d_cliff_magnitude"] == pytest.approx(4 / 9)
    assert m["AUC_failure_positive"] == pytest.approx(13 / 18)
    assert m["cohens_d_pooled"] == pytest.approx(np.sqrt(2 / 3))
    # Two normal samples one SD apart (failures higher): Cohen's d → 1 and
    # A12 = P(S > F) = Φ(−1/√2) = 0.2398; n = 1000 each, tolerances about 4 standard errors.
    rng = np.random.default_rng(0)
    header, table = metrics_table(_score_rows(rng.normal(0, 1, 1000), rng.normal(1, 1, 1000)), "max")
    m = dict(zip(header, table[0]))
    assert m["A12"] == pytest.approx(norm.cdf(-1 / np.sqrt(2)), abs=0.04)
    assert m["d_cliff_magnitude"] == pytest.approx(2 * (0.5 - norm.cdf(-1 / np.sqrt(2))), abs=0.08)
    assert m["cohens_d_pooled"] == pytest.approx(1.0, abs=0.2)
    assert m["A12_lo"] < m["A12"] < m["A12_hi"]


def test_report_refuses_a_folder_that_is_no_campaign(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "campaign.json" in err and err.count("\n") == 1
    assert not (tmp_path / "report").exists()


def test_report_refuses_unknown_table(campaign, capsys):
    assert cli.main(["report", str(campaign), "--tables", "success,colours", "--out", str(campaign / "r2")]) == 2
    assert "colours" in capsys.readouterr().err and not (campaign / "r2").exists()


# ------------------------------------------------------------------ tables on hand-made rows
def _trial(task="wipes_near_red_cup", condition="standard", mode="default", trial=0, success=False, gate=False,
           safety="enforce", **extra):
    row = {"task": task, "condition": condition, "mode": mode, "trial": trial, "seed": 100 + trial,
           "success": success, "smd_gate": gate, "safety_mode": safety, "halted_by_smd": False,
           "protective_stop": False, "halt_zone": None, "scores": {}}
    row.update(extra)
    return row


def _as_dicts(header, table):
    return [dict(zip(header, line, strict=True)) for line in table]


def test_success_table_order_blanks_and_unpaired_rows():
    from reconvla_ur5.campaign.report import success_table

    rows = ([_trial(mode="cqr", trial=i, success=i < 2, safety="observe") for i in range(3)]  # no default there
            + [_trial(mode="cqr", trial=i, success=True, gate=True) for i in range(3)]
            + [_trial(mode="default", trial=i, success=i == 0, gate=True) for i in range(3)]
            + [_trial(mode="cqr", trial=i, success=i == 1) for i in range(3)]
            + [_trial(mode="default", trial=i, gate=False, seed=900 + i) for i in range(3)])  # other seeds
    header, table = success_table(rows)
    got = _as_dicts(header, table)
    # Sorted by condition, then gate, then safety, then mode: gate before safety.
    assert [(r["smd_gate"], r["safety"], r["mode"]) for r in got] == [
        ("SMD gate", "enforce", "default"), ("SMD gate", "enforce", "cqr"),
        ("no SMD gate", "enforce", "default"), ("no SMD gate", "enforce", "cqr"), ("no SMD gate", "observe", "cqr")]
    gated = got[1]  # cqr 3/3 against default 1/3 on the same seeds: 2 discordant pairs, p = 2·(1/2)² = 0.5
    assert (gated["successes"], gated["n"], gated["pairs"], gated["mode_only"], gated["default_only"]) == (3, 3, 3, 2, 0)
    assert gated["diff_to_default"] == pytest.approx(2 / 3) and gated["paired_exact_p"] == pytest.approx(0.5)
    unpaired, alone = got[3], got[4]  # default's seeds differ; observe has no default at all
    assert unpaired["diff_to_default"] == pytest.approx(1 / 3)
    assert [unpaired[c] for c in ("pairs", "mode_only", "default_only", "paired_exact_p")] == [None] * 4
    assert [alone[c] for c in ("diff_to_default", "pairs", "paired_exact_p")] == [None] * 3
    assert all(v is None for k, v in got[0].items() if k in ("diff_to_default", "pairs", "paired_exact_p"))


def test_pooled_rows_sort_by_gate_then_safety():
    from reconvla_ur5.campaign.report import success_table

    rows = [_trial(task=t, mode="cqr", gate=g, safety=s, trial=0) for t in ("wipes_near_red_cup", "other_task")
            for s in ("observe", "enforce") for g in (False, True)]
    got = [r for r in _as_dicts(*success_table(rows)) if r["task"] == "all tasks"]
    assert [(r["smd_gate"], r["safety"]) for r in got] == [("SMD gate", "enforce"), ("SMD gate", "observe"),
                                                          ("no SMD gate", "enforce"), ("no SMD gate", "observe")]
    assert [r["n"] for r in got] == [2, 2, 2, 2]


def test_metrics_table_with_one_outcome_missing_or_constant_scores():
    from reconvla_ur5.campaign.report import metrics_table

    def scored(ok, smd, variant=None, api=None):
        scores = {"smd": {"max": smd}}
        if variant is not None:
            scores["cqr_piw"] = {"max": variant}
        if api is not None:
            scores["A-PI"] = {"max": api}
        return _trial(success=ok, scores=scores)

    # One success among failures is enough for the metrics; the variant exists on successes
    # only (no failure: blanks), and the score after it still gets its row.
    rows = [scored(True, 1.0, variant=0.5, api=0.1)] + [scored(False, v, api=v / 10) for v in (2.0, 3.0, 4.0)]
    header, table = metrics_table(rows, "max")
    got = {r["method"]: r for r in _as_dicts(header, table)}
    assert list(got) == ["SMD", "CQR variant cqr_piw", "A-PI"]
    assert (got["SMD"]["n_success"], got["SMD"]["n_failure"]) == (1, 3) and got["SMD"]["A12"] == pytest.approx(0.0)
    assert got["SMD"]["AUC_failure_positive"] == pytest.approx(1.0)
    piw = got["CQR variant cqr_piw"]
    assert (piw["n_success"], piw["n_failure"]) == (1, 0)
    assert all(piw[c] is None for c in header[5:])
    assert got["A-PI"]["AUC_failure_positive"] == pytest.approx(1.0)
    # Exactly one failure works the same way round.
    header, table = metrics_table([scored(False, 5.0)] + [scored(True, v) for v in (1.0, 2.0)], "max")
    assert _as_dicts(header, table)[0]["AUC_failure_positive"] == pytest.approx(1.0)
    # Constant scores: ρ undefined (None, not NaN) and no bootstrap interval.
    header, table = metrics_table([scored(True, 2.0), scored(False, 2.0), scored(True, 2.0), scored(False, 2.0)], "max")
    m = _as_dicts(header, table)[0]
    assert m["abs_spearman_rho"] is None and m["A12"] == pytest.approx(0.5)
    assert m["A12_lo"] is None and m["A12_hi"] is None
    # All successes: the row is there, with blanks.
    header, table = metrics_table([scored(True, v) for v in (1.0, 2.0)], "max")
    assert len(table) == 1 and len(table[0]) == len(header) and all(v is None for v in table[0][5:])


def test_threshold_judging_and_one_outcome_campaigns():
    from reconvla_ur5.campaign.report import _judged, threshold_analysis

    def traced(ok, trace):
        return _trial(success=ok, smd_trace=trace, scores={"smd": {"max": max(trace)}})

    all_ok = [traced(True, [1.0, 2.0]), traced(True, [1.5, 3.0])]
    assert threshold_analysis(all_ok, 2.5) == (None, [])
    assert threshold_analysis([traced(False, [1.0, 4.0])], 2.5) == (None, [])
    # Judged on successes only: no failure to detect (TPR blank), one of two flagged; a row
    # without scores takes no part.
    line = _judged(all_ok + [_trial(success=False)], 2.5, "x")
    assert line[:5] == ["x", 2.5, 2, 0, 2] and line[5:8] == [None, None, None]
    assert line[8] == pytest.approx(0.5) and line[11] == pytest.approx(0.5)
    no_scores = {k: v for k, v in _trial(success=False).items() if k != "scores"}
    assert _judged([no_scores, traced(False, [3.0])], 2.5, "y")[2:5] == [1, 1, 0]


def test_shift_table_single_task_unknown_condition_and_missing_mode():
    from reconvla_ur5.campaign.report import shift_table

    rows = ([_trial(condition=c, mode="default", trial=i, success=i == 0) for c in ("fog", "standard") for i in range(2)]
            + [_trial(condition="standard", mode="cqr", trial=i, success=True) for i in range(2)])
    header, table = shift_table(rows)
    got = _as_dicts(header, table)
    # One task: no "all tasks" row; the unknown condition after the known ones; cqr not run in fog.
    assert [(r["task"], r["condition"]) for r in got] == [("wipes_near_red_cup", "standard"),
                                                         ("wipes_near_red_cup", "fog")]
    fog = got[1]
    assert fog["default_n"] == 2 and all(fog[c] is None for c in header if c.startswith("cqr_"))
    assert got[0]["cqr_rate"] == 1.0 and got[0]["cqr_default_only"] == 0 and got[0]["cqr_mode_only"] == 1


def test_coverage_table_with_one_two_and_unknown_condition_episodes():
    import statsmodels.api as sm

    from reconvla_ur5.campaign.report import coverage_table

    def cov(condition, decisions, covered, bound, error=0.1):
        return _trial(condition=condition, coverage={"decisions": decisions, "covered": covered,
                                                     "bound_sum": bound, "error_sum": error})

    rows = [cov("fog", 4, 3, 0.4), cov("standard", 4, 2, 0.8), cov("standard", 2, 2, 0.2)]
    header, table = coverage_table(rows, 0.9)
    got = _as_dicts(header, table)
    assert [r["condition"] for r in got] == ["standard", "fog"]
    two, one = got
    # Two episodes: the clustered interval, as statsmodels' cluster-robust OLS on the decisions gives it.
    y = np.array([1, 1, 0, 0, 1, 1], float)
    fit = sm.OLS(y, np.ones(6)).fit(cov_type="cluster", cov_kwds={"groups": np.array([0, 0, 0, 0, 1, 1])})
    lo, hi = fit.conf_int()[0]
    assert two["coverage"] == pytest.approx(4 / 6) and two["decisions"] == 6 and two["episodes"] == 2
    assert two["coverage_lo"] == pytest.approx(lo) and two["coverage_hi"] == pytest.approx(hi)
    # One episode: its mean, no interval.
    assert one["coverage"] == pytest.approx(0.75) and one["mean_bound"] == pytest.approx(0.1)
    assert one["coverage_lo"] is None and one["bound_hi"] is None and one["nominal"] == 0.9


def test_edge_table_counts_zones_successes_and_unpaired_gates():
    from reconvla_ur5.campaign.report import edge_table

    on = [_trial(gate=True, trial=0, halted_by_smd=True, halt_zone="warning"),
          _trial(gate=True, trial=1, halted_by_smd=True, halt_zone="safe"),
          _trial(gate=True, trial=2, halted_by_smd=True, halt_zone="warning"),
          _trial(gate=True, trial=3, halted_by_smd=True, protective_stop=True, halt_zone=None),
          _trial(gate=True, trial=4, success=True)]
    off = [_trial(trial=i, protective_stop=i < 4) for i in range(5)]
    got = {r["setting"]: r for r in _as_dicts(*edge_table(on + off))}
    g = got["SMD gate"]
    # Proactive halts: halted without a protective stop (3); zones named in order, the halt with
    # a stop has no zone; one success.
    assert (g["n"], g["protective_stops"], g["proactive_smd_halts"], g["missed_detections"]) == (5, 1, 3, 1)
    assert g["zone_at_halt"] == "None: 1, safe: 1, warning: 2" and g["successes"] == 1
    # Paired on trial: gate off stopped in 4 trials, gate on in 1 of those: 3 discordant, p = 2·(1/2)³.
    assert g["ps_paired_exact_p_vs_no_gate"] == pytest.approx(0.25)
    # Gate on in a task the gate-off trials never ran: nothing to pair.
    header, table = edge_table([_trial(task="other_task", gate=True, trial=0)] + off)
    assert {r["setting"]: r for r in _as_dicts(header, table)}["SMD gate"]["ps_paired_exact_p_vs_no_gate"] is None
