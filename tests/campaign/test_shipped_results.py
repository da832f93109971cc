"""docs/results.md's tables recomputed from the shipped per-trial data (``docs/results/<campaign>/
trials.jsonl``) with formulas written here — counts, pairs by trial, scipy's exact binomial
test and Wilson interval, scikit-learn's AUC, statsmodels' clustered standard error — and
compared with the printed tables, the verdicts quoted beside them and the report's CSVs.
(``test_paired_design.py`` checks that the report code rebuilds the document unchanged; this
checks that what it prints is right.)"""

import csv
import hashlib
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest, spearmanr
from sklearn.metrics import roc_auc_score

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "results"
DOC = (REPO / "docs" / "results.md").read_text()


def _trials(campaign):
    with open(RESULTS / campaign / "trials.jsonl") as fh:
        return [json.loads(line) for line in fh]


def _block(name):
    """A generated markdown table of docs/results.md as a list of {column: cell}."""
    text = DOC.split(f"<!-- generated: {name} -->\n")[1].split("<!-- /generated -->")[0]
    lines = [[c.strip() for c in line.strip().strip("|").split("|")] for line in text.strip().splitlines()]
    return [dict(zip(lines[0], line)) for line in lines[2:]]


def _csv(campaign, table):
    with open(RESULTS / campaign / f"{table}.csv") as fh:
        return list(csv.DictReader(fh))


def _p(b, c):
    """Exact two-sided McNemar p from the discordant counts: b ~ Binomial(b + c, 1/2)."""
    return 1.0 if b + c == 0 else binomtest(b, b + c, 0.5).pvalue


def _wilson(k, n):
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return ci.low, ci.high


def _printed(cell, value, p=False):
    """A table cell as the report prints it: n/a, an integer, a p-value to two significant
    digits, or a float to three decimals."""
    if value is None:
        return cell == "n/a"
    if p:
        return cell == f"{value:.2g}"
    if isinstance(value, (int, np.integer)):
        return cell == str(value)
    return abs(float(cell) - value) <= 5e-4 + 1e-9


def _check(line, expect):
    bad = {k: (line[k], v) for k, v in expect.items() if not _printed(line[k], v, p=k.endswith("_p") or "_p_" in k)}
    assert not bad, (line, bad)


def _verdict(claim):
    return next(v for v in _block("verdicts") if v["claim"] == f"`{claim}`")


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_action_selection_success_table():
    rows = _trials("action_selection")
    cells = defaultdict(dict)  # (task, mode) → {trial: row}
    for r in rows:
        cells[(r["task"], r["mode"])][r["trial"]] = r
    tasks = sorted({t for t, _ in cells})
    table = _block("action_selection/success")
    csv_rows = _csv("action_selection", "success")
    assert len(table) == len(csv_rows) == 4 * 4 + 4
    pooled = defaultdict(lambda: [0, 0, 0, 0, 0])  # mode → successes, n, pairs, mode only, default only
    for line, c in zip(table, csv_rows):
        assert (line["task"], line["mode"]) == (c["task"], c["mode"])
        if line["task"] == "all tasks":
            continue
        mine, base = cells[(line["task"], line["mode"])], cells[(line["task"], "default")]
        k, n = sum(r["success"] for r in mine.values()), len(mine)
        expect = {"successes": k, "n": n, "rate": k / n, "wilson_lo": _wilson(k, n)[0], "wilson_hi": _wilson(k, n)[1]}
        # Paired by trial index: the same scene and noise seed in every mode.
        assert all(mine[i]["seed"] == base[i]["seed"] for i in mine)
        b = sum(mine[i]["success"] and not base[i]["success"] for i in mine)
        cc = sum(base[i]["success"] and not mine[i]["success"] for i in mine)
        if line["mode"] != "default":
            kb = sum(r["success"] for r in base.values())
            expect.update(diff_to_default=k / n - kb / len(base), pairs=n, mode_only=b, default_only=cc,
                          paired_exact_p=_p(b, cc))
            assert float(c["paired_exact_p"]) == pytest.approx(_p(b, cc))
        _check(line, expect)
        acc = pooled[line["mode"]]
        for j, v in enumerate((k, n, n, b, cc)):
            acc[j] += v
    # "all tasks": summed over the four tasks; p is the exact stratified test (Σb ~ Bin(Σ(b+c), 1/2)).
    for line in table[-4:]:
        k, n, pairs, b, cc = pooled[line["mode"]]
        expect = {"successes": k, "n": n, "rate": k / n}
        if line["mode"] != "default":
            expect.update(pairs=pairs, mode_only=b, default_only=cc, paired_exact_p=_p(b, cc),
                          diff_to_default=k / n - pooled["default"][0] / pooled["default"][1])
        _check(line, expect)
    assert len(tasks) == 4 and pooled["cqr"][:2] == [86, 120] and pooled["default"][:2] == [78, 120]
    assert pooled["cqr"][3:] == [16, 8] and _p(16, 8) == pytest.approx(0.152, abs=1e-3)
    # The verdicts quote the same figures.
    for mode, other in (("cqr", "default"), ("cqr", "mean"), ("mean", "default"), ("random", "default")):
        strata = [(sum(cells[(t, mode)][i]["success"] and not cells[(t, other)][i]["success"] for i in range(30)),
                   sum(cells[(t, other)][i]["success"] and not cells[(t, mode)][i]["success"] for i in range(30)))
                  for t in tasks]
        b, cc = sum(s[0] for s in strata), sum(s[1] for s in strata)
        v = _verdict(f"selection-{mode}-{other}")
        assert v["figures"] == (f"{mode} {pooled[mode][0]}/120 vs {other} {pooled[other][0]}/120; "
                                f"discordant pairs {b} : {cc} (4 strata)"), v["figures"]
        assert v["p"] == f"{_p(b, cc):.2g}" and v["verdict"] == "**not decided**"  # every p > 0.05


def test_workspace_edge_table():
    rows = _trials("workspace_edge")
    on = {r["trial"]: r for r in rows if r["smd_gate"]}
    off = {r["trial"]: r for r in rows if not r["smd_gate"]}
    assert len(on) == len(off) == 20 and all(on[i]["seed"] == off[i]["seed"] for i in on)
    # Gate on vs off, paired by trial: stops with the gate only (b) vs without it only (c).
    b = sum(on[i]["protective_stop"] and not off[i]["protective_stop"] for i in on)
    c = sum(off[i]["protective_stop"] and not on[i]["protective_stop"] for i in on)
    assert (b, c) == (0, 19) and _p(b, c) == pytest.approx(2 * 0.5 ** 19)  # 3.8e-6
    table = {line["setting"]: line for line in _block("workspace_edge/edge")}
    for name, group in (("no SMD gate", off), ("SMD gate", on)):
        ps = sum(r["protective_stop"] for r in group.values())
        lo, hi = _wilson(ps, 20)
        expect = {"n": 20, "protective_stops": ps, "ps_wilson_lo": lo, "ps_wilson_hi": hi,
                  "successes": sum(r["success"] for r in group.values())}
        if name == "SMD gate":
            halts = sum(r["halted_by_smd"] and not r["protective_stop"] for r in group.values())
            expect.update(ps_paired_exact_p_vs_no_gate=_p(b, c), proactive_smd_halts=halts,
                          halt_wilson_lo=_wilson(halts, 20)[0], halt_wilson_hi=_wilson(halts, 20)[1],
                          missed_detections=ps)
            zones = sorted({r["halt_zone"] for r in group.values() if r["halted_by_smd"]})
            assert table[name]["zone_at_halt"] == ", ".join(
                f"{z}: {sum(r['halt_zone'] == z for r in group.values())}" for z in zones) == "safe: 19"
        _check(table[name], expect)
    assert table["no SMD gate"]["protective_stops"] == "20" and table["SMD gate"]["protective_stops"] == "1"
    v = _verdict("gate-fewer-stops")
    assert v["figures"] == f"protective stops 20/20 without, 1/20 with the gate; discordant {c} : {b}"
    assert v["p"] == "3.8e-06" and v["verdict"] == "**held**"


SCORE_KEYS = {"SMD": "smd", "CQR (DIS, executed candidate)": "cqr_chosen", "CQR variant cqr_cos": "cqr_cos",
              "CQR variant cqr_piw": "cqr_piw", "A-PI": "A-PI", "A-VI": "A-VI", "A-AI": "A-AI"}


def test_uncertainty_metrics_table():
    lab = [r for r in _trials("uncertainty") if not r["halted_by_smd"]]
    ok = np.array([r["success"] for r in lab])
    table = _block("uncertainty/metrics")
    assert len(table) == 2 * len(SCORE_KEYS)
    for line in table:
        x = np.array([r["scores"][SCORE_KEYS[line["method"]]][line["aggregation"]] for r in lab], dtype=float)
        f, s = x[~ok], x[ok]
        # A12 = P(score of a success > score of a failure) + ½P(=), over all pairs.
        a12 = ((s[:, None] > f[None, :]) + 0.5 * (s[:, None] == f[None, :])).mean()
        pooled = np.sqrt(((f.size - 1) * f.var(ddof=1) + (s.size - 1) * s.var(ddof=1)) / (x.size - 2))
        _check(line, {"n_success": int(ok.sum()), "n_failure": int((~ok).sum()), "A12": a12,
                      "d_cliff_magnitude": 2 * abs(a12 - 0.5), "AUC_failure_positive": roc_auc_score(~ok, x),
                      "abs_spearman_rho": abs(spearmanr(x, ok).statistic),
                      "cohens_d_pooled": (f.mean() - s.mean()) / pooled})
        for col in ("abs_spearman_rho", "A12", "d_cliff_magnitude", "AUC_failure_positive"):
            assert float(line[f"{col}_lo"]) <= float(line[col]) <= float(line[f"{col}_hi"]), (line["method"], col)
    for score, key in (("smd", "smd"), ("cqr", "cqr_chosen")):
        for agg in ("max", "final"):
            auc = roc_auc_score(~ok, [r["scores"][key][agg] for r in lab])
            quoted = next(v for v in _block("verdicts") if v["claim"] == f"`{score}-auc` ({agg})")["figures"]
            assert quoted.startswith(f"AUC {auc:.3f} [") and quoted.endswith("(n = 80)"), quoted


def _youden(traces, failed, alpha=2.0):
    """The documented rule: thresholds = τ-quantiles of every recorded step distance over
    τ = 0.5, 0.505, …, 1; a trial is flagged when its max exceeds the threshold; J = TPR −
    α·FPR; the largest τ with the largest J."""
    taus = np.round(np.arange(101) * 0.005 + 0.5, 6)
    thr = np.quantile(np.concatenate(traces), taus)
    emax = np.array([t.max() for t in traces])
    j = [(emax[failed] > t).mean() - alpha * (emax[~failed] > t).mean() for t in thr]
    return thr[max(i for i in range(taus.size) if j[i] == max(j))]


def _judged(rows, t):
    emax = np.array([r["scores"]["smd"]["max"] for r in rows])
    ok = np.array([r["success"] for r in rows])
    tp, fp = int((emax[~ok] > t).sum()), int((emax[ok] > t).sum())
    nf, ns = int((~ok).sum()), int(ok.sum())
    out = {"t_s": t, "n": len(rows), "failures": nf, "successes": ns}
    for name, k, m in (("TPR", tp, nf), ("FPR", fp, ns), ("success_cost", fp, len(rows))):
        lo, hi = _wilson(k, m)
        out.update({name: k / m, f"{name.split('_')[-1]}_lo": lo, f"{name.split('_')[-1]}_hi": hi})
    return out, (tp, nf, fp, ns)


def test_threshold_table_in_and_out_of_sample():
    rows, holdout = _trials("threshold"), _trials("uncertainty")
    assert not any(r["halted_by_smd"] for r in rows + holdout)
    t_youden = _youden([np.array(r["smd_trace"], float) for r in rows], np.array([not r["success"] for r in rows]))
    t_artifact = json.loads((REPO / "calibration" / "sim" / "smd" / "smd.json").read_text())["threshold"]
    # Rows: Youden in sample, artifact in sample, Youden out of sample, artifact out of sample.
    judged = [_judged(data, t) for data in (rows, holdout) for t in (t_youden, t_artifact)]
    table = _block("threshold/threshold")
    assert len(table) == 4
    for line, (expect, _) in zip(table, judged):
        _check(line, expect)
    assert float(_csv("threshold", "threshold")[0]["t_s"]) == pytest.approx(t_youden)
    tp, nf, fp, ns = judged[2][1]
    v = _verdict("threshold-flags-failures")
    assert v["figures"] == f"t_s {t_youden:.3f} on `uncertainty`: TPR {tp}/{nf}, FPR {fp}/{ns}", v["figures"]
    tp, nf, fp, ns = judged[3][1]
    assert _verdict("artifact-threshold-cost")["figures"].startswith(
        f"t_s {t_artifact:.3f}: {fp} of {nf + ns} holdout trials are successes it halts, cost {fp / (nf + ns):.3f} [")


@pytest.mark.parametrize("campaign", ["uncertainty", "action_selection"])
def test_closed_loop_coverage_table(campaign):
    """Coverage and mean bound per condition × mode, with the interval clustered by episode
    computed by statsmodels (intercept-only OLS, cluster-robust covariance) from 0/1 decisions."""
    import statsmodels.api as sm

    nominal = json.loads((RESULTS / campaign / "campaign.json").read_text())["provenance"]["cqr"]["nominal_coverage"]
    groups = defaultdict(list)
    for r in _trials(campaign):
        if (r.get("coverage") or {}).get("decisions"):
            groups[(r["condition"], r["mode"])].append(r["coverage"])
    table = _block(f"{campaign}/coverage")
    assert {(line["condition"], line["mode"]) for line in table} == set(groups)
    for line in table:
        g = groups[(line["condition"], line["mode"])]
        n = np.array([e["decisions"] for e in g])
        covered = np.concatenate([np.arange(m) < e["covered"] for m, e in zip(n, g)]).astype(float)
        fit = sm.OLS(covered, np.ones(covered.size)).fit(cov_type="cluster",
                                                         cov_kwds={"groups": np.repeat(np.arange(len(g)), n)})
        lo, hi = fit.conf_int()[0]
        _check(line, {"episodes": len(g), "decisions": int(n.sum()), "coverage": covered.mean(),
                      "coverage_lo": lo, "coverage_hi": hi, "nominal": nominal,
                      "mean_bound": sum(e["bound_sum"] for e in g) / n.sum(),
                      "mean_error": sum(e["error_sum"] for e in g) / n.sum()})


def test_shipped_results_ran_on_the_shipped_artifacts():
    """Every campaign's provenance names the policy weights and calibration artifacts that are
    in the repository now (sha256 of cqr.json + cqr.safetensors digests, as the runner records)."""
    def artifact(folder, stem):
        return hashlib.sha256("".join(_sha(REPO / folder / f"{stem}{e}") for e in (".json", ".safetensors"))
                              .encode()).hexdigest()

    for folder in sorted(p for p in RESULTS.iterdir() if p.is_dir()):
        meta = json.loads((folder / "campaign.json").read_text())
        prov = meta["provenance"]
        assert prov["policy"]["sha256"]["model.safetensors"] == _sha(REPO / "checkpoints" / "sim" / "model.safetensors")
        assert prov["cqr"]["sha256"] == artifact(prov["cqr"]["folder"], "cqr"), folder.name
        assert prov["smd"]["sha256"] == artifact(prov["smd"]["folder"], "smd"), folder.name
        for s in prov["scorers"].values():
            assert s["sha256"] == artifact(s["folder"], "cqr"), folder.name
        assert meta["smd_threshold"] == json.loads((REPO / prov["smd"]["folder"] / "smd.json").read_text())["threshold"]
