"""A campaign folder on disk: what is done, what was interrupted, atomically.

::

    DIR/campaign.json              the spec as run (cells, seeds, trials) and the artifacts' provenance
    DIR/results/<cell>/<i>.json    one results row per completed trial (temp name, fsync, rename)
    DIR/episodes/<cell>-t<i>/      the trial's episode: steps.jsonl, episode.json, scores.json
    DIR/running/<cell>-t<i>.json   in-progress marker: written when a trial starts, removed when
                                   its row is committed; one left behind = an interrupted trial
    DIR/staging/                   episodes being written (moved into episodes/ before the row)
    DIR/summary.json               every row as ``{"episodes": [...]}`` — the layout
                                   ``reconvla-ur5 run --out`` writes, so ``calibrate smd --campaign
                                   DIR`` reads a campaign as it reads a run

A trial counts exactly when its row exists: the episode folder is complete before the row is
written, and a trial without a row is run again from its seed (its partial folders removed).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from reconvla_ur5.files import write_json_atomic

CAMPAIGN_JSON = "campaign.json"
SUMMARY_JSON = "summary.json"


def trial_name(cell_id: str, index: int) -> str:
    return f"{cell_id}-t{index:04d}"


def write_json_durable(path: Path, data) -> None:
    """Write JSON with fsync before and after the rename (a crash leaves the old file or the
    new one, never a torn one)."""
    write_json_atomic(path, data, indent=1, durable=True)


class CampaignStore:
    """Reads and writes one campaign folder (see the module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.results = self.root / "results"
        self.episodes = self.root / "episodes"
        self.running = self.root / "running"
        self.staging = self.root / "staging"

    # ----------------------------------------------------------------- campaign metadata
    def exists(self) -> bool:
        return (self.root / CAMPAIGN_JSON).is_file()

    def read_campaign(self) -> dict:
        path = self.root / CAMPAIGN_JSON
        if not path.is_file():
            raise ValueError(f"{self.root}: no {CAMPAIGN_JSON}; not a campaign folder "
                             f"(`reconvla-ur5 campaign --spec FILE --out DIR` writes one)")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None

    def write_campaign(self, meta: dict) -> None:
        write_json_durable(self.root / CAMPAIGN_JSON, meta)

    # ----------------------------------------------------------------------- trial state
    def row_path(self, cell_id: str, index: int) -> Path:
        return self.results / cell_id / f"{index:04d}.json"

    def done(self, cell_id: str, index: int) -> bool:
        return self.row_path(cell_id, index).is_file()

    def orphaned(self, cell_id: str, index: int) -> bool:
        """A row whose episode folder is gone: the trial's record is incomplete, so it does not count."""
        return self.done(cell_id, index) and not (self.episodes / trial_name(cell_id, index)).is_dir()

    def markers(self) -> dict[str, dict]:
        """In-progress markers by trial name (trials that started and have no row yet)."""
        out = {}
        for p in sorted(self.running.glob("*.json")) if self.running.is_dir() else []:
            try:
                out[p.stem] = json.loads(p.read_text())
            except (json.JSONDecodeError, OSError):
                out[p.stem] = {}  # torn by the kill: the trial still re-runs from its derived seed
        return out

    def mark_running(self, name: str, info: dict) -> None:
        write_json_durable(self.running / f"{name}.json", info)

    def discard_partial(self, cell_id: str, index: int) -> None:
        """Remove what an interrupted or orphaned trial left: its row (an orphan's), its episode
        folder (no row means it never counted) and its marker."""
        name = trial_name(cell_id, index)
        self.row_path(cell_id, index).unlink(missing_ok=True)
        shutil.rmtree(self.episodes / name, ignore_errors=True)
        (self.running / f"{name}.json").unlink(missing_ok=True)

    def clear_staging(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)

    def commit(self, cell_id: str, index: int, staged: Path, row: dict) -> None:
        """Move the staged episode into place, then write the row (the trial now counts),
        then drop the marker."""
        name = trial_name(cell_id, index)
        final = self.episodes / name
        shutil.rmtree(final, ignore_errors=True)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staged, final)
        row = dict(row, episode_dir=str(final.relative_to(self.root)))
        write_json_durable(self.row_path(cell_id, index), row)
        (self.running / f"{name}.json").unlink(missing_ok=True)

    # ---------------------------------------------------------------------------- rows
    def rows(self) -> list[dict]:
        """Every committed row, in (cell, trial) order."""
        out = []
        for p in sorted(self.results.glob("*/*.json")) if self.results.is_dir() else []:
            try:
                out.append(json.loads(p.read_text()))
            except json.JSONDecodeError as err:
                raise ValueError(f"{p}: not valid JSON ({err})") from None
        return out

    def write_summary(self, meta: dict) -> None:
        """``summary.json`` in ``run --out``'s layout (``episodes`` = the rows)."""
        write_json_atomic(self.root / SUMMARY_JSON, {
            "command": "campaign", "campaign": meta.get("name"), "config": meta.get("config"),
            "smd_threshold": meta.get("smd_threshold"), "k": meta.get("k"), "episodes": self.rows()})
