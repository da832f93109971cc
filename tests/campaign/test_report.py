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
