"""``campaign --all``: every campaign of a claims file on the twin, the reports with their
per-trial data, the results document's generated blocks — and ``report --all`` rebuilding the
same document from the shipped data alone (the short version of the full-size run)."""

import json

from reconvla_ur5 import cli
from reconvla_ur5.campaign.results import load_results


def test_all_campaigns_reports_and_document(cell, helpers, tmp_path, capsys):
    _, write_spec = helpers
    specs = tmp_path / "campaigns"
    specs.mkdir()
    for name, modes, extra in (("tiny_sel", ("default", "cqr"), ""),
                               ("tiny_unc", ("default",), 'tables = ["success", "metrics", "coverage"]\n'),
                               ("tiny_thr", ("default",), 'experiment = "threshold"\nholdout = "tiny_unc"\n')):
        text = write_spec(specs / f"{name}.toml", cell / "sim.toml", trials=2, max_steps=3, modes=modes,
                          extra=extra).read_text()
        text = text.replace('name = "tiny"', f'name = "{name}"')
        if 'experiment = "threshold"' in text:
            text = text.replace('experiment = "selection"\n', "", 1)
        (specs / f"{name}.toml").write_text(text)
    (specs / "claims.toml").write_text('''alpha = 0.05
campaigns = ["tiny_unc", "tiny_thr", "tiny_sel"]
[[claim]]
id = "cqr-default"
paper = "CQR beats default"
campaign = "tiny_sel"
test = "success_paired"
better = "cqr"
worse = "default"
[[claim]]
id = "oos"
paper = "the threshold flags failures"
campaign = "tiny_thr"
test = "threshold_oos"
''')
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n\n<!-- generated: tiny_sel/success -->\n<!-- /generated -->\n\n"
                   "<!-- generated: tiny_unc/coverage -->\n<!-- /generated -->\n\n"
                   "<!-- generated: verdicts -->\n<!-- /generated -->\n")
    args = ["campaign", "--all", "--out", str(tmp_path / "out"), "--claims", str(specs / "claims.toml"),
            "--results", str(tmp_path / "results"), "--doc", str(doc), "--quiet"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "campaign tiny_sel" in out and "3 generated blocks rebuilt" in out
    for name, n in (("tiny_sel", 4), ("tiny_unc", 2), ("tiny_thr", 2)):
        res = load_results(tmp_path / "results" / name)
        assert len(res.rows) == n and (tmp_path / "results" / name / "report.md").is_file()
        assert str(tmp_path) not in json.dumps(res.meta) + json.dumps(res.rows)
    text = doc.read_text()
    assert "| cqr-default |" not in text and "`cqr-default`" in text and "**not decided**" in text
    assert "| standard | default |" in text  # the coverage block: a row per condition and mode
    # The threshold report judges its Youden threshold on the holdout campaign's trials.
    # (Every trial of the random policy fails, so there is no threshold to choose: n/a, not a stand-in.)
    assert "n/a" in (tmp_path / "results" / "tiny_thr" / "report.md").read_text()

    # The shipped folders alone rebuild the same document; a second --all runs no trial again.
    assert cli.main(["report", "--all", "--claims", str(specs / "claims.toml"), "--results",
                     str(tmp_path / "results"), "--doc", str(doc)]) == 0
    assert doc.read_text() == text
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "out").glob("*/results/*/*.json")}
    assert cli.main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "out").glob("*/results/*/*.json")} == before
    assert doc.read_text() == text
