"""All five campaigns in one go (``campaign --all``), their shipped reports and the results
document (``report --all``), as ``campaigns/claims.toml`` lists them.

Each campaign runs from ``campaigns/NAME.toml`` (the folder of the claims file) into
``OUT/NAME`` — resumable like any campaign — then its report and per-trial data go to
``RESULTS/NAME`` (the threshold campaign judged on its holdout's trials), and the generated
blocks of the results document are rebuilt from ``RESULTS`` alone.
"""

from __future__ import annotations

from pathlib import Path

from reconvla_ur5.campaign.claims import Suite
from reconvla_ur5.files import shown_path


def spec_path(suite: Suite, name: str) -> Path:
    return suite.source.parent / f"{name}.toml"


def run_suite(suite: Suite, out: Path, results_dir: Path, doc: Path | None, *, resume: bool = False,
              workers: int | None = 1, trials: int | None = None, progress: bool = True, backend: str = "local",
              address: str | None = None, log=print) -> list[str]:
    """Run every campaign of ``suite`` (a finished one is resumed: nothing re-runs), report each
    into ``results_dir`` and regenerate ``doc``; returns the report folders."""
    from reconvla_ur5.campaign.runner import describe, run_campaign
    from reconvla_ur5.campaign.spec import load_spec

    specs = []
    for name in suite.campaigns:  # every spec is checked before the first trial runs
        spec = load_spec(spec_path(suite, name))
        specs.append(spec.with_trials(trials) if trials is not None else spec)
    for spec in specs:
        folder = Path(out) / spec.name
        log(f"campaign {spec.name}: {len(spec.cells)} cells × {spec.trials} trials → {shown_path(folder)}")
        rows = run_campaign(spec, folder, resume=resume or (folder / "campaign.json").is_file(), workers=workers,
                            progress=progress, backend=backend, address=address, log=log)
        log(describe(spec, rows))
    return report_suite(suite, results_dir, doc, campaigns_dir=Path(out), log=log)


def report_suite(suite: Suite, results_dir: Path, doc: Path | None, *, campaigns_dir: Path | None = None,
                 log=print) -> list[str]:
    """Each campaign's report and per-trial data into ``results_dir`` — from its campaign
    folder under ``campaigns_dir`` when given, else rebuilt from the shipped data (a campaign
    not shipped yet is left out) — then the generated blocks of ``doc``."""
    from reconvla_ur5.campaign.report import build_report
    from reconvla_ur5.campaign.results_doc import regenerate

    source = Path(campaigns_dir) if campaigns_dir is not None else Path(results_dir)
    folders, names = [], []
    for name in suite.campaigns:
        if (source / name / "campaign.json").is_file():
            names.append(name)
        elif campaigns_dir is not None:
            raise ValueError(f"{source / name}: no campaign {name!r} here (run `reconvla-ur5 campaign --all`)")
        else:  # its verdicts then read "not decided (campaign not in the results)"
            log(f"{shown_path(source / name)}: not shipped yet, left out")
    for name in names:
        out = build_report(source / name, Path(results_dir) / name)
        folders.append(shown_path(out))
        log(f"report: {shown_path(out / 'report.md')}")
    if doc is not None:
        blocks = regenerate(Path(doc), Path(results_dir), suite)
        log(f"{shown_path(doc)}: {len(blocks)} generated blocks rebuilt")
    return folders
