"""The generated blocks of ``docs/results.md``: tables rebuilt from the shipped per-trial data
in ``docs/results/<campaign>/`` and the claims' verdicts, so every number in the document
comes from files a reader has.

A block is written in the document as::

    <!-- generated: action_selection/success -->
    ... (replaced) ...
    <!-- /generated -->

``NAME/TABLE`` is a report table of campaign NAME (``success``, ``metrics``, ``threshold``,
``shift``, ``coverage``, ``edge``) and ``verdicts`` the claims' verdict table
(:mod:`reconvla_ur5.campaign.claims`); the text between the markers is regenerated, the rest
of the document is left as written.
"""

from __future__ import annotations

import re
from pathlib import Path

from reconvla_ur5.campaign import claims as cl
from reconvla_ur5.campaign import report as rep
from reconvla_ur5.campaign.results import Results, load_results
from reconvla_ur5.files import write_text_atomic

BLOCK = re.compile(r"(<!-- generated: (?P<name>[A-Za-z0-9_./-]+) -->\n)(?P<body>.*?)(<!-- /generated -->)", re.DOTALL)


def load_all(results_dir: Path, suite: cl.Suite) -> dict[str, Results]:
    """Every campaign of ``suite`` that has shipped data under ``results_dir``."""
    return {name: load_results(results_dir / name) for name in suite.campaigns
            if (results_dir / name / "trials.jsonl").is_file()}


def table_markdown(name: str, data: dict[str, Results]) -> str:
    """The markdown of one block: ``CAMPAIGN/TABLE`` or ``verdicts`` (needs the suite)."""
    campaign, _, table = name.partition("/")
    if campaign not in data:
        raise ValueError(f"generated block {name!r}: no shipped data for campaign {campaign!r}")
    res = data[campaign]
    rows = res.rows
    if table == "success":
        return rep._render(*rep.success_table(rows))[0]
    if table == "shift":
        return rep._render(*rep.shift_table(rows))[0]
    if table == "edge":
        return rep._render(*rep.edge_table(rows))[0]
    if table == "coverage":
        return rep._render(*rep.coverage_table(rows, res.meta.get("provenance", {}).get("cqr", {})
                                               .get("nominal_coverage")))[0]
    if table == "metrics":
        declared = tuple(res.spec.get("aggregations") or ("max",))
        h, t = [], []
        for a in declared:
            h, part = rep.metrics_table(rows, a)
            t += part
        return rep._render(h, t)[0]
    if table == "threshold":
        holdout = data.get(res.spec.get("holdout") or "")
        chosen, t = rep.threshold_analysis(rows, res.meta.get("smd_threshold"), holdout.rows if holdout else None)
        return "n/a (one outcome only)" if chosen is None else rep._render(rep.THRESHOLD_HEADER, t)[0]
    raise ValueError(f"generated block {name!r}: unknown table {table!r}")


def regenerate(doc: Path, results_dir: Path, suite: cl.Suite) -> list[str]:
    """Rewrite every generated block of ``doc`` (atomically); returns the blocks' names."""
    text = doc.read_text()
    data = load_all(results_dir, suite)
    verdicts = cl.verdict_table(cl.evaluate(suite, data))
    names = []

    def body(m: re.Match) -> str:
        names.append(m["name"])
        md = verdicts if m["name"] == "verdicts" else table_markdown(m["name"], data)
        return f"{m.group(1)}{md}\n{m.group(4)}"

    new = BLOCK.sub(body, text)
    if new != text:
        write_text_atomic(doc, new)
    return names
