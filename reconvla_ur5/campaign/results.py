"""A campaign's per-trial data as shipped in ``docs/results/<campaign>/``: one JSON object per
trial in ``trials.jsonl`` and the campaign's spec and provenance in ``campaign.json``, every
path relative to the repository.

``report`` reads a campaign through :func:`load_results` whether it is a campaign folder
(``campaign --out DIR``: the rows are exported first) or a shipped one, so every table and
plot is computed from exactly the data a reader gets. A trial row holds its outcome, end
reason, seeds, per-method aggregated scores, coverage sums and (for the tables that need
them) its SMD trace; :data:`FIELDS` lists them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from reconvla_ur5.campaign.store import CAMPAIGN_JSON, CampaignStore
from reconvla_ur5.files import REPO_ROOT, repo_relative, write_text_atomic

TRIALS_JSONL = "trials.jsonl"
FIELDS = ("campaign", "cell", "cell_axes", "trial", "seed", "attempt", "task", "condition", "mode", "smd_gate",
          "safety_mode", "k", "success", "end_reason", "halted_by_smd", "protective_stop", "steps", "max_steps",
          "halts", "holds", "halt_zone", "zone_steps", "scores", "coverage", "smd_threshold", "wall_s")
TRACE_TABLES = ("metrics", "threshold")  # tables that read per-step SMD traces (Youden sweep, trace plots)


@dataclass(frozen=True)
class Results:
    """A campaign's metadata (``campaign.json``, paths repo-relative) and its trial rows."""

    meta: dict
    rows: list[dict]
    source: str  # the folder it was read from, repo-relative

    @property
    def spec(self) -> dict:
        return self.meta.get("spec", {})


def _relative_meta(meta: dict) -> dict:
    """``campaign.json`` with every path relative to the checkout the campaign ran in (its
    ``checkout``; this one for older campaigns): the provenance's folders and files, the
    spec's source and config."""
    out = json.loads(json.dumps(meta))
    root = out.pop("checkout", None) or REPO_ROOT

    def rel(path):
        return repo_relative(path, root)

    spec = out.get("spec", {})
    for key in ("source", "config"):
        if key in spec:
            spec[key] = rel(spec[key])
    spec["scorers"] = {k: rel(v) for k, v in spec.get("scorers", {}).items()}
    if "config" in out:
        out["config"] = rel(out["config"])
    prov = out.get("provenance", {})
    if "checkpoint" in prov.get("policy", {}):
        prov["policy"]["checkpoint"] = rel(prov["policy"]["checkpoint"])
    for key in ("cqr", "smd"):
        if key in prov:
            prov[key]["folder"] = rel(prov[key]["folder"])
    for s in prov.get("scorers", {}).values():
        s["folder"] = rel(s["folder"])
    if "files" in prov:
        prov["files"] = {rel(k): v for k, v in prov["files"].items()}
    return out


def _smd_trace(path: Path) -> list[float]:
    out = []
    with open(path) as fh:
        for line in fh:
            v = json.loads(line).get("smd")
            if v is not None:  # fault records carry no distance
                out.append(float(v))  # exact: the sweep and the flags must see the same maxima
    return out


def export_rows(root: Path, rows: list[dict], traces: bool) -> list[dict]:
    """The shipped form of a campaign folder's rows: :data:`FIELDS`, plus ``smd_trace`` (the
    recorded distance of every step) when ``traces``."""
    out = []
    for r in rows:
        if not (Path(root) / str(r.get("episode_dir"))).is_dir():
            raise ValueError(f"{Path(root) / 'results' / r['cell']}: trial {r['trial']}'s episode folder "
                             f"{r.get('episode_dir')} is missing; `campaign --resume` re-runs it")
        row = {k: r.get(k) for k in FIELDS}
        if traces:
            row["smd_trace"] = _smd_trace(Path(root) / r["episode_dir"] / "steps.jsonl")
        out.append(row)
    return out


def write_results(folder: Path, results: Results) -> None:
    """``campaign.json`` and ``trials.jsonl`` into ``folder`` (a report folder being written)."""
    write_text_atomic(folder / CAMPAIGN_JSON, json.dumps(results.meta, indent=1) + "\n")
    write_text_atomic(folder / TRIALS_JSONL, "".join(json.dumps(r, separators=(",", ":")) + "\n"
                                                    for r in results.rows))


def _read_shipped(folder: Path) -> Results:
    meta_path, rows_path = folder / CAMPAIGN_JSON, folder / TRIALS_JSONL
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err})") from None
    rows = []
    for n, line in enumerate(rows_path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{rows_path}:{n}: not a JSON object ({err})") from None
        missing = [k for k in ("cell", "trial", "success", "scores") if k not in row]
        if not isinstance(row, dict) or missing:
            raise ValueError(f"{rows_path}:{n}: a trial row needs {missing or 'an object'}")
        rows.append(row)
    return Results(meta, rows, repo_relative(folder.resolve()))


def load_results(folder: str | Path, tables: tuple[str, ...] | None = None) -> Results:
    """A campaign folder (exported on the fly) or a shipped results folder, as :class:`Results`.

    ``tables``: the report tables wanted (default the spec's): SMD traces are exported only
    when one of them needs them."""
    folder = Path(folder)
    if (folder / TRIALS_JSONL).is_file():
        return _read_shipped(folder)
    store = CampaignStore(folder)
    meta = store.read_campaign()
    rows = store.rows()
    if not rows:
        raise ValueError(f"{folder / 'results'}: no completed trial to report")
    wanted = tables or tuple(meta.get("spec", {}).get("tables") or ("success",))
    return Results(_relative_meta(meta), export_rows(folder, rows, any(t in TRACE_TABLES for t in wanted)),
                   repo_relative(folder.resolve()))
