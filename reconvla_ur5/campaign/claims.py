"""The paper's claims as declared before the runs (``campaigns/claims.toml``) and their
verdicts — held / not held / not decided — computed from the campaigns' per-trial data.

Every claim names its campaign, its test and the test's parameters; the verdict rule and
``alpha`` are the file's, so no metric, aggregation or threshold is picked after seeing the
data. The tests are those of :mod:`reconvla_ur5.campaign.report` (paired success tests, the
metric bootstrap, the out-of-sample threshold) so a verdict and its report table agree.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reconvla_ur5.campaign import report as rep
from reconvla_ur5.campaign.results import Results
from reconvla_ur5.files import REPO_ROOT, read_toml
from reconvla_ur5.reliability.metrics import (
    AGGREGATIONS,
    auroc,
    auroc_difference_interval,
    fisher_exact_p,
    metric_intervals,
    wilson_interval,
)

CLAIMS_TOML = REPO_ROOT / "campaigns" / "claims.toml"
TESTS = {"success_paired": ("better", "worse"), "score_auc": ("method",), "score_above": ("method", "versus"),
         "threshold_oos": (), "cost_below": ("threshold", "max_cost"), "gate_stops": ()}
OPTIONAL = {"expect", "conditions", "aggregations"}
HELD, NOT_HELD, UNDECIDED = "held", "not held", "not decided"


@dataclass(frozen=True)
class Suite:
    """The campaigns in their running order, ``alpha`` and the claims (dicts as written)."""

    alpha: float
    campaigns: tuple[str, ...]
    claims: tuple[dict, ...]
    source: Path


def load_suite(path: Path = CLAIMS_TOML) -> Suite:
    """Read and check ``claims.toml``; a problem is a one-line ``ValueError`` naming the claim."""
    data = read_toml(path, "claims file")
    where = str(path)
    alpha = data.get("alpha")
    if not isinstance(alpha, float) or not 0 < alpha < 1:
        raise ValueError(f"{where}: alpha: expected a number in (0, 1), got {alpha!r}")
    campaigns = data.get("campaigns")
    if not isinstance(campaigns, list) or not campaigns or not all(isinstance(c, str) for c in campaigns):
        raise ValueError(f"{where}: campaigns: expected a list of campaign names")
    claims = data.get("claim", [])
    seen = set()
    for i, c in enumerate(claims):
        cid = c.get("id", f"claim[{i}]")
        test = c.get("test")
        if test not in TESTS:
            raise ValueError(f"{where}: {cid}: test: expected one of {sorted(TESTS)}, got {test!r}")
        need = {"id", "paper", "campaign", "test", *TESTS[test]}
        missing, unknown = sorted(need - set(c)), sorted(set(c) - need - OPTIONAL)
        if missing or unknown:
            raise ValueError(f"{where}: {cid}: " + (f"missing {missing}" if missing else f"unknown keys {unknown}"))
        if c["campaign"] not in campaigns:
            raise ValueError(f"{where}: {cid}: campaign {c['campaign']!r} is not in campaigns")
        if any(a not in AGGREGATIONS for a in c.get("aggregations", ["max"])):
            raise ValueError(f"{where}: {cid}: aggregations: expected some of {AGGREGATIONS}")
        if cid in seen:
            raise ValueError(f"{where}: claim id {cid!r} appears twice")
        seen.add(cid)
    return Suite(float(alpha), tuple(campaigns), tuple(claims), Path(path))


def _verdict(significant: bool, direction: int, expect_difference: bool = True) -> str:
    """``direction``: +1 the claimed way, −1 the other, 0 none."""
    if not expect_difference:
        return NOT_HELD if significant else UNDECIDED
    if not significant:
        return UNDECIDED
    return HELD if direction > 0 else NOT_HELD


def _sign(x: float) -> int:
    return int(np.sign(x)) if np.isfinite(x) else 0


def _success_paired(c: dict, res: Results, alpha: float) -> list[dict]:
    conditions = c.get("conditions", ["standard"])
    rows = [r for r in res.rows if r["condition"] in conditions]
    cells = rep._group(rows, lambda r: (r["task"], r["condition"], r["mode"]))
    strata = [(cells[(t, k, c["better"])], cells[(t, k, c["worse"])]) for t, k, m in sorted(cells)
              if m == c["better"] and (t, k, c["worse"]) in cells]
    if not strata:
        return [dict(figures=f"no paired {c['better']} / {c['worse']} cells", p=None, verdict=UNDECIDED)]
    test = rep.paired_test(strata)
    a = sum(bool(r["success"]) for s, _ in strata for r in s)
    b = sum(bool(r["success"]) for _, s in strata for r in s)
    n = sum(len(s) for s, _ in strata)
    if test is None:
        return [dict(figures=f"{c['better']} {a}/{n}, {c['worse']} {b}/{n}: unpaired seeds", p=None,
                     verdict=UNDECIDED)]
    _, only_a, only_b, p = test
    figures = (f"{c['better']} {a}/{n} vs {c['worse']} {b}/{n}; discordant pairs {only_a} : {only_b} "
               f"({len(strata)} strata)")
    return [dict(figures=figures, p=p, verdict=_verdict(p < alpha, _sign(only_a - only_b),
                                                        c.get("expect") != "no difference"))]


def _score_auc(c: dict, res: Results, alpha: float) -> list[dict]:
    out = []
    for agg in c.get("aggregations", ["max"]):
        x, ok = rep.score_vectors(res.rows, c["method"], agg)
        if ok.all() or not ok.any():
            out.append(dict(aggregation=agg, figures="one outcome only", p=None, verdict=UNDECIDED))
            continue
        m = auroc(x, ok)
        lo, hi = metric_intervals(x, ok, confidence=1 - alpha, n_resamples=rep.BOOT_RESAMPLES,
                                  seed=rep.BOOT_SEED)["auroc"]
        significant = lo > 0.5 or hi < 0.5
        out.append(dict(aggregation=agg, figures=f"AUC {m:.3f} [{lo:.3f}, {hi:.3f}] (n = {ok.size})",
                        p=None, verdict=_verdict(significant, _sign(m - 0.5))))
    return out


def _score_above(c: dict, res: Results, alpha: float) -> list[dict]:
    out = []
    for agg in c.get("aggregations", ["max"]):
        for other in c["versus"]:
            both = [r for r in rep.labelled(res.rows)
                    if all((r["scores"].get(k) or {}).get(agg) is not None for k in (c["method"], other))]
            ok = np.array([r["success"] for r in both], dtype=bool)
            if ok.all() or not ok.any():
                out.append(dict(aggregation=agg, versus=other, figures="one outcome only", p=None,
                                verdict=UNDECIDED))
                continue
            x = np.array([r["scores"][c["method"]][agg] for r in both], dtype=float)
            y = np.array([r["scores"][other][agg] for r in both], dtype=float)
            diff, lo, hi = auroc_difference_interval(x, y, ok, confidence=1 - alpha, n_resamples=rep.BOOT_RESAMPLES,
                                                     seed=rep.BOOT_SEED)
            out.append(dict(aggregation=agg, versus=other,
                            figures=f"ΔAUC {diff:+.3f} [{lo:+.3f}, {hi:+.3f}] vs {other} (n = {ok.size})", p=None,
                            verdict=_verdict(lo > 0 or hi < 0, _sign(diff))))
    return out


def _youden(res: Results):
    chosen, _ = rep.threshold_analysis(res.rows, None)
    return None if chosen is None else chosen.threshold


def _flag_counts(rows: list[dict], threshold: float) -> tuple[int, int, int, int]:
    lab = [r for r in rep.labelled(rows) if rep._episode_max(r) is not None]
    fail = [rep._episode_max(r) > threshold for r in lab if not r["success"]]
    ok = [rep._episode_max(r) > threshold for r in lab if r["success"]]
    return sum(fail), len(fail), sum(ok), len(ok)


def _threshold_oos(c: dict, res: Results, holdout: Results | None, alpha: float) -> list[dict]:
    t = _youden(res)
    if t is None or holdout is None:
        return [dict(figures="no threshold chosen" if t is None else "no holdout campaign", p=None,
                     verdict=UNDECIDED)]
    tp, nf, fp, ns = _flag_counts(holdout.rows, t)
    if nf == 0 or ns == 0:
        return [dict(figures="the holdout has one outcome only", p=None, verdict=UNDECIDED)]
    p = fisher_exact_p(tp, nf, fp, ns)
    return [dict(figures=f"t_s {t:.3f} on `{holdout.meta.get('name')}`: TPR {tp}/{nf}, FPR {fp}/{ns}", p=p,
                 verdict=_verdict(p < alpha, _sign(tp / nf - fp / ns)))]


def _cost_below(c: dict, res: Results, holdout: Results | None, alpha: float) -> list[dict]:
    t = _youden(res) if c["threshold"] == "youden" else res.meta.get("smd_threshold")
    if t is None or holdout is None:
        return [dict(figures="no threshold" if t is None else "no holdout campaign", p=None, verdict=UNDECIDED)]
    _, nf, fp, ns = _flag_counts(holdout.rows, t)
    n = nf + ns
    lo, hi = wilson_interval(fp, n, z=_z(alpha))
    verdict = HELD if hi < c["max_cost"] else NOT_HELD if lo > c["max_cost"] else UNDECIDED
    return [dict(figures=f"t_s {t:.3f}: {fp} of {n} holdout trials are successes it halts, cost {fp / n:.3f} "
                         f"[{lo:.3f}, {hi:.3f}] vs {c['max_cost']}", p=None, verdict=verdict)]


def _z(alpha: float) -> float:
    from statistics import NormalDist

    return NormalDist().inv_cdf(1 - alpha / 2)


def _gate_stops(c: dict, res: Results, alpha: float) -> list[dict]:
    gate = rep._group(res.rows, lambda r: (r["task"], r["condition"], r["mode"], bool(r.get("smd_gate"))))
    strata = [(gate[k], gate[(*k[:3], False)]) for k in sorted(gate) if k[3] and (*k[:3], False) in gate]
    stop = lambda r: bool(r.get("protective_stop"))
    test = rep.paired_test(strata, stop) if strata else None
    if test is None:
        return [dict(figures="no paired gate on / off cells", p=None, verdict=UNDECIDED)]
    n, gate_only, nogate_only, p = test
    on = sum(stop(r) for s, _ in strata for r in s)
    off = sum(stop(r) for _, s in strata for r in s)
    return [dict(figures=f"protective stops {off}/{n} without, {on}/{n} with the gate; discordant "
                         f"{nogate_only} : {gate_only}", p=p, verdict=_verdict(p < alpha, _sign(nogate_only - gate_only)))]


def evaluate(suite: Suite, results: dict[str, Results]) -> list[dict]:
    """One verdict row per claim (and per aggregation / baseline where the claim lists several):
    ``id, paper, campaign, test, aggregation, versus, figures, p, verdict``."""
    out = []
    for c in suite.claims:
        res = results.get(c["campaign"])
        if res is None:
            rows = [dict(figures=f"campaign {c['campaign']} not in the results", p=None, verdict=UNDECIDED)]
        elif c["test"] == "success_paired":
            rows = _success_paired(c, res, suite.alpha)
        elif c["test"] == "score_auc":
            rows = _score_auc(c, res, suite.alpha)
        elif c["test"] == "score_above":
            rows = _score_above(c, res, suite.alpha)
        elif c["test"] == "gate_stops":
            rows = _gate_stops(c, res, suite.alpha)
        else:
            holdout = results.get(res.spec.get("holdout") or "")
            fn = _threshold_oos if c["test"] == "threshold_oos" else _cost_below
            rows = fn(c, res, holdout, suite.alpha)
        for r in rows:
            out.append({"id": c["id"], "paper": c["paper"], "campaign": c["campaign"], "test": c["test"],
                        "aggregation": r.get("aggregation"), "versus": r.get("versus"), "figures": r["figures"],
                        "p": r["p"], "verdict": r["verdict"]})
    return out


def verdict_table(verdicts: list[dict]) -> str:
    """The verdicts as a markdown table (the generated block of ``docs/results.md``)."""
    lines = ["| claim | paper's ordering | test | figures | p | verdict |", "|---|---|---|---|---|---|"]
    for v in verdicts:
        tag = " ".join(x for x in (v["aggregation"], f"vs {v['versus']}" if v["versus"] else None) if x)
        p = "–" if v["p"] is None else f"{v['p']:.2g}"
        lines.append(f"| `{v['id']}`{f' ({tag})' if tag else ''} | {v['paper']} | {v['test']} | {v['figures']} | {p} "
                     f"| **{v['verdict']}** |")
    return "\n".join(lines)
