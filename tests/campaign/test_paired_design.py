"""The campaign design of the paper's claims: paired success tests, fair baselines, declared
claims and their verdicts, the results document rebuilt from shipped per-trial data.

Rows are built by hand here (known answers); the twin-run versions are in test_report.py and
test_all_campaigns.py."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest
from statsmodels.stats.contingency_tables import mcnemar

from reconvla_ur5 import cli
from reconvla_ur5.campaign import claims as cl
from reconvla_ur5.campaign import report as rep
from reconvla_ur5.campaign.results import Results, load_results, write_results
from reconvla_ur5.campaign.results_doc import regenerate
from reconvla_ur5.campaign.runner import _episode_scores
from reconvla_ur5.campaign.spec import load_spec

REPO = Path(__file__).resolve().parents[2]


def _row(task, mode, trial, success, *, condition="standard", seed=None, gate=False, stop=False, scores=None,
         trace=None):
    return {"task": task, "condition": condition, "mode": mode, "trial": trial, "success": success,
            "seed": 1000 + trial if seed is None else seed, "smd_gate": gate, "safety_mode": "enforce",
            "halted_by_smd": False, "protective_stop": stop, "cell": f"{task}-{condition}-{mode}-{gate}",
            "scores": scores or {}, "smd_trace": trace, "end_reason": "success" if success else "max_steps"}


def _paired_rows(outcomes: dict):
    """``{task: (default outcomes, cqr outcomes)}`` → rows, trial i paired."""
    rows = []
    for task, (base, cqr) in outcomes.items():
        rows += [_row(task, "default", i, bool(s)) for i, s in enumerate(base)]
        rows += [_row(task, "cqr", i, bool(s)) for i, s in enumerate(cqr)]
    return rows


RNG = np.random.default_rng(3)
OUTCOMES = {"wipes_near_red_cup": (RNG.random(30) < 0.4, RNG.random(30) < 0.7),
            "yellow_box_between_cubes": (RNG.random(30) < 0.2, RNG.random(30) < 0.3)}


def test_success_table_is_paired_per_task_and_stratified_over_tasks():
    header, table = rep.success_table(_paired_rows(OUTCOMES))
    lines = [dict(zip(header, t)) for t in table]
    b_all = c_all = 0
    for task, (base, cqr) in OUTCOMES.items():
        line = next(x for x in lines if x["task"] == task and x["mode"] == "cqr")
        b, c = int(np.sum(cqr & ~base)), int(np.sum(~cqr & base))
        table2 = [[int(np.sum(cqr & base)), b], [c, int(np.sum(~cqr & ~base))]]
        assert (line["mode_only"], line["default_only"], line["pairs"]) == (b, c, 30)
        assert line["paired_exact_p"] == pytest.approx(mcnemar(table2, exact=True).pvalue)
        b_all, c_all = b_all + b, c_all + c
    pooled = next(x for x in lines if x["task"] == "all tasks" and x["mode"] == "cqr")
    assert (pooled["mode_only"], pooled["default_only"]) == (b_all, c_all)
    assert pooled["paired_exact_p"] == pytest.approx(binomtest(b_all, b_all + c_all).pvalue)
    assert next(x for x in lines if x["mode"] == "default")["paired_exact_p"] is None


def test_unpaired_seeds_get_no_paired_test():
    rows = _paired_rows(OUTCOMES)
    for r in rows:
        if r["mode"] == "cqr":
            r["seed"] += 7  # what a campaign from before paired seeds holds
    header, table = rep.success_table(rows)
    cqr = [dict(zip(header, t)) for t in table if t[4] == "cqr"]
    assert all(x["paired_exact_p"] is None and x["diff_to_default"] is not None for x in cqr)


def test_edge_table_pairs_gate_on_and_off_by_trial():
    off = [True] * 15 + [False] * 5
    on = [True] * 4 + [False] * 16
    rows = [_row("wipes_near_red_cup_edge", "default", i, False, gate=False, stop=s) for i, s in enumerate(off)]
    rows += [_row("wipes_near_red_cup_edge", "default", i, False, gate=True, stop=s) for i, s in enumerate(on)]
    header, table = rep.edge_table(rows)
    gated = dict(zip(header, next(t for t in table if t[0] == "SMD gate")))
    assert gated["ps_paired_exact_p_vs_no_gate"] == pytest.approx(mcnemar([[4, 0], [11, 5]], exact=True).pvalue)


def _results(rows, name="action_selection", **spec):
    return Results({"name": name, "experiment": "x", "spec": {"seed": 0, **spec}, "smd_threshold": 1.5}, rows, name)


def _suite(*claims):
    return cl.Suite(0.05, ("action_selection", "uncertainty", "threshold", "workspace_edge"), claims,
                    REPO / "campaigns" / "claims.toml")


def _claim(**kw):
    return {"id": "c", "paper": "p", **kw}


def test_paired_success_verdicts():
    strong = {"wipes_near_red_cup": ([False] * 20 + [True] * 10, [True] * 30)}
    none = {"wipes_near_red_cup": ([True, False] * 15, [True, False] * 15)}
    c = _claim(campaign="action_selection", test="success_paired", better="cqr", worse="default")
    rev = _claim(campaign="action_selection", test="success_paired", better="default", worse="cqr")
    eq = dict(c, expect="no difference")
    verdict = lambda claim, o: cl.evaluate(_suite(claim), {"action_selection": _results(_paired_rows(o))})[0]
    assert verdict(c, strong)["verdict"] == cl.HELD and "20 : 0" in verdict(c, strong)["figures"]
    assert verdict(rev, strong)["verdict"] == cl.NOT_HELD
    assert verdict(c, none)["verdict"] == cl.UNDECIDED
    assert verdict(eq, strong)["verdict"] == cl.NOT_HELD and verdict(eq, none)["verdict"] == cl.UNDECIDED


def _score_rows(n=40, seed=0):
    rng = np.random.default_rng(seed)
    ok = np.arange(n) % 2 == 0
    rows = []
    for i in range(n):
        smd = float(rng.normal(0 if ok[i] else 2.5))  # separates
        noise = float(rng.normal())                   # does not
        trace = [smd - 1.0, smd]
        rows.append(_row("wipes_near_red_cup", "default", i, bool(ok[i]), trace=trace,
                         scores={"smd": {"max": smd, "final": smd}, "A-PI": {"max": noise, "final": noise}}))
    return rows


def test_score_verdicts():
    res = _results(_score_rows(), name="uncertainty")
    claims = (_claim(id="a", campaign="uncertainty", test="score_auc", method="smd", aggregations=["max", "final"]),
              _claim(id="b", campaign="uncertainty", test="score_auc", method="A-PI"),
              _claim(id="c", campaign="uncertainty", test="score_above", method="smd", versus=["A-PI"]),
              _claim(id="d", campaign="uncertainty", test="score_above", method="A-PI", versus=["smd"]))
    v = {(x["id"], x["aggregation"]): x["verdict"] for x in cl.evaluate(_suite(*claims), {"uncertainty": res})}
    assert v == {("a", "max"): cl.HELD, ("a", "final"): cl.HELD, ("b", "max"): cl.UNDECIDED,
                 ("c", "max"): cl.HELD, ("d", "max"): cl.NOT_HELD}


def test_threshold_verdicts_are_out_of_sample():
    chosen_on = _results(_score_rows(seed=1), name="threshold", holdout="uncertainty")
    holdout = _results(_score_rows(seed=2), name="uncertainty")
    claims = (_claim(id="oos", campaign="threshold", test="threshold_oos"),
              _claim(id="cost", campaign="threshold", test="cost_below", threshold="youden", max_cost=0.9))
    v = cl.evaluate(_suite(*claims), {"threshold": chosen_on, "uncertainty": holdout})
    assert v[0]["verdict"] == cl.HELD and "on `uncertainty`" in v[0]["figures"]
    assert v[1]["verdict"] == cl.HELD
    # Without its holdout there is no out-of-sample figure: not decided, never an in-sample stand-in.
    assert all(x["verdict"] == cl.UNDECIDED for x in cl.evaluate(_suite(*claims), {"threshold": chosen_on}))


def test_gate_verdict():
    off = [True] * 15 + [False] * 5
    on = [True] * 4 + [False] * 16
    rows = [_row("edge", "default", i, False, gate=False, stop=s) for i, s in enumerate(off)]
    rows += [_row("edge", "default", i, False, gate=True, stop=s) for i, s in enumerate(on)]
    c = _claim(campaign="workspace_edge", test="gate_stops")
    (v,) = cl.evaluate(_suite(c), {"workspace_edge": _results(rows, name="workspace_edge")})
    assert v["verdict"] == cl.HELD and v["p"] == pytest.approx(mcnemar([[4, 0], [11, 5]], exact=True).pvalue)


def test_shipped_claims_name_the_shipped_specs():
    suite = cl.load_suite()
    specs = {p.stem for p in (REPO / "campaigns").glob("*.toml") if p.name != "claims.toml"}
    assert set(suite.campaigns) == specs
    for name in suite.campaigns:
        assert load_spec(REPO / "campaigns" / f"{name}.toml").name == name
    assert {c["test"] for c in suite.claims} == set(cl.TESTS)
    assert load_spec(REPO / "campaigns" / "threshold.toml").holdout in suite.campaigns


@pytest.mark.parametrize("text, word", [("alpha = 2.0\ncampaigns = ['a']\n", "alpha"),
                                        ("alpha = 0.05\ncampaigns = ['a']\n[[claim]]\nid = 'x'\ntest = 'vibes'\n",
                                         "test"),
                                        ("alpha = 0.05\ncampaigns = ['a']\n[[claim]]\nid = 'x'\npaper = ''\n"
                                         "campaign = 'b'\ntest = 'gate_stops'\n", "not in campaigns")])
def test_bad_claims_file_is_one_line(tmp_path, text, word):
    path = tmp_path / "claims.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=word) as err:
        cl.load_suite(path)
    assert "\n" not in str(err.value)


def test_results_document_blocks_are_rebuilt_from_shipped_data(tmp_path):
    results = tmp_path / "results"
    (results / "action_selection").mkdir(parents=True)
    write_results(results / "action_selection", _results(_paired_rows(OUTCOMES)))
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n\nprose stays\n\n<!-- generated: action_selection/success -->\nstale\n"
                   "<!-- /generated -->\n\n<!-- generated: verdicts -->\n<!-- /generated -->\nend\n")
    suite = _suite(_claim(campaign="action_selection", test="success_paired", better="cqr", worse="default"))
    assert regenerate(doc, results, suite) == ["action_selection/success", "verdicts"]
    text = doc.read_text()
    assert "stale" not in text and "prose stays" in text and text.endswith("end\n")
    assert "| all tasks |" in text and "**held**" in text or "**not decided**" in text
    again = doc.read_text()
    regenerate(doc, results, suite)
    assert doc.read_text() == again  # idempotent
    doc.write_text("<!-- generated: shift_campaign/shift -->\n<!-- /generated -->\n")
    with pytest.raises(ValueError, match="shift_campaign"):
        regenerate(doc, results, suite)


def test_baselines_leave_the_gripper_out_by_default(tmp_path):
    """One gripper toggle must not move A-PI / A-VI / A-AI: the 0 / 1 grip command would swamp
    the pose deltas (std 0.5 against 0.001–0.03)."""
    rng = np.random.default_rng(0)
    pose = rng.normal(0, 0.01, size=(20, 6))
    scores = {}
    for name, grip in (("steady", np.zeros(20)), ("toggle", (np.arange(20) >= 10).astype(float))):
        folder = tmp_path / name
        folder.mkdir()
        actions = np.column_stack([pose, grip])
        (folder / "steps.jsonl").write_text("".join(json.dumps({"action": a.tolist(), "command": {}}) + "\n"
                                                    for a in actions))
        scores[name] = {dims: _episode_scores(folder, {}, {}, dims) for dims in ("pose", "all")}
    for key in ("A-PI", "A-VI", "A-AI"):
        assert scores["toggle"]["pose"][key] == scores["steady"]["pose"][key]
        assert scores["toggle"]["all"][key]["max"] > 2 * scores["steady"]["all"][key]["max"]
    # The pose-only A-PI is the mean |Δa| over the 6 pose components, by hand.
    d1 = np.abs(np.diff(pose[-8:], axis=0)).mean()
    assert scores["steady"]["pose"]["A-PI"]["final"] == pytest.approx(d1)


def test_shipped_results_rebuild_docs_results_md(tmp_path):
    """`report --all` on a copy of the shipped docs/results rebuilds docs/results.md unchanged:
    every generated number comes from the shipped per-trial data."""
    suite = cl.load_suite()
    shipped = [n for n in suite.campaigns if (REPO / "docs" / "results" / n / "trials.jsonl").is_file()]
    doc = (REPO / "docs" / "results.md").read_text()
    if not shipped:  # nothing shipped yet: then the document may not claim generated numbers either
        assert "<!-- generated:" not in doc
        return
    shutil.copytree(REPO / "docs" / "results", tmp_path / "results")
    (tmp_path / "results.md").write_text(doc)
    assert cli.main(["report", "--all", "--results", str(tmp_path / "results"), "--doc",
                     str(tmp_path / "results.md")]) == 0
    assert (tmp_path / "results.md").read_text() == doc
    for name in shipped:
        for csv in (REPO / "docs" / "results" / name).glob("*.csv"):
            assert (tmp_path / "results" / name / csv.name).read_text() == csv.read_text(), csv
        assert load_results(tmp_path / "results" / name).rows == load_results(REPO / "docs" / "results" / name).rows


def test_success_bars_take_a_cell_that_always_succeeds(tmp_path):
    """Wilson's upper bound at n successes of n = 30 falls 1e-16 below the rate: no negative bar."""
    rows = [_row("wipes_near_red_cup", "default", i, True) for i in range(30)]
    rep.plot_success_bars(rows, tmp_path / "bars.png")
    assert (tmp_path / "bars.png").stat().st_size > 0
