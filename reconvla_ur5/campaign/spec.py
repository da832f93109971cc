"""Campaign spec files (TOML): which cells, how many trials, which seeds, which tables.

A campaign is a grid of *cells* (task × condition × mode × SMD gate × safety mode) with
``trials`` trials each. The shipped specs live in ``campaigns/`` at the repository root::

    name = "action_selection"            # names the campaign in its outputs
    experiment = "selection"             # selection | uncertainty | threshold | shift | edge
    description = "..."                  # free text, copied into the report
    seed = 0                             # campaign seed; trial seeds derive from it
    trials = 30                          # per cell (`campaign --trials-per-cell N` overrides)
    config = "../configs/sim.toml"       # loop configuration; relative to this file
    k = 10                               # candidates per decision (default: the config's)
    max_steps = 150                      # optional: actions per trial (default: the task's)
    tables = ["success"]                 # optional: report tables (default: by experiment)
    aggregations = ["max", "final"]      # optional: the per-episode score aggregations the
                                         # metrics are decided on, declared before the run (the
                                         # others are reported as labelled extras)
    baseline_dims = "pose"               # optional: A-PI / A-VI / A-AI over the 6 pose dims
                                         # ("pose", as DIS leaves the gripper out) or all 7 ("all")
    holdout = "uncertainty"              # optional: the campaign (name) whose trials judge this
                                         # one's chosen threshold out of sample

    [grid]                               # every combination is one cell; a missing axis takes
    task = ["wipes_near_red_cup"]        # its default (condition "standard", mode = config's,
    condition = ["standard"]             # smd_gate = config's, safety = config's)
    mode = ["default", "random", "mean", "cqr"]
    smd_gate = [false]
    safety = ["enforce"]

    [scorers]                            # optional: extra CQR variants scoring the executed
    cqr_cos = "../calibration/sim/cqr-cos"   # candidate of every decision (name = folder)

    [overrides.loop]                     # optional: keys of the loop configuration changed for
    decision_timeout_s = 60.0            # this campaign ([section] key = value, as in the config)

Trial seeds are a pure function of (campaign seed, task, condition, trial index)
(:func:`trial_seed`): trial i of every mode, gate and safety setting of one task × condition
runs the same scene and draws the same noise stream (the loop seeds its generators from the
trial seed), so the cells compare **paired**; a resumed or re-run trial repeats exactly, and
adding trials to a cell keeps the old ones.
"""

from __future__ import annotations

import hashlib
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

from reconvla_ur5.files import read_toml
from reconvla_ur5.reliability.metrics import AGGREGATIONS
from reconvla_ur5.reliability.selection import MODES
from reconvla_ur5.robot.safety import MODES as SAFETY_MODES

EXPERIMENTS = ("selection", "uncertainty", "threshold", "shift", "edge")
TABLES = ("success", "metrics", "threshold", "shift", "coverage", "edge")
DEFAULT_TABLES = {"selection": ("success", "coverage"), "uncertainty": ("success", "metrics", "coverage"),
                  "threshold": ("success", "threshold"), "shift": ("success", "shift", "coverage"),
                  "edge": ("success", "edge")}
AXES = ("task", "condition", "mode", "smd_gate", "safety")

_KEYS = {"name", "experiment", "description", "seed", "trials", "config", "k", "max_steps", "tables",
         "aggregations", "baseline_dims", "holdout", "grid", "scorers", "overrides"}
BASELINE_DIMS = ("pose", "all")
DEFAULT_AGGREGATIONS = ("max", "final")  # the spec's rule (max) and the paper's real-robot rule (final)
OVERRIDABLE = ("servo", "safety", "loop")  # reliability / robot / policy come from the grid and the config
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")  # \Z: "$" would let a trailing newline through


@dataclass(frozen=True)
class Cell:
    """One combination of the grid. ``None`` = the configuration's value."""

    task: str
    condition: str = "standard"
    mode: str | None = None
    smd_gate: bool | None = None
    safety: str | None = None

    @property
    def id(self) -> str:
        """A stable, file-name-safe name, e.g. ``wipes_near_red_cup-standard-cqr-gate-observe``."""
        parts = [self.task, self.condition, self.mode or "cfgmode"]
        parts.append({None: "cfggate", True: "gate", False: "nogate"}[self.smd_gate])
        parts.append(self.safety or "cfgsafety")
        return "-".join(parts)

    def as_dict(self) -> dict:
        return {a: getattr(self, a) for a in AXES}


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed and validated spec file (see the module docstring)."""

    name: str
    experiment: str
    seed: int
    trials: int
    config: Path
    cells: tuple[Cell, ...]
    source: str
    description: str = ""
    k: int | None = None
    max_steps: int | None = None
    tables: tuple[str, ...] = ()
    aggregations: tuple[str, ...] = DEFAULT_AGGREGATIONS
    baseline_dims: str = "pose"
    holdout: str | None = None
    scorers: dict[str, Path] = field(default_factory=dict)
    overrides: dict[str, dict] = field(default_factory=dict)

    def with_trials(self, trials: int) -> CampaignSpec:
        """The same spec with another trial count per cell (``--trials-per-cell``)."""
        if not (isinstance(trials, int) and trials >= 1):
            raise ValueError(f"--trials-per-cell: expected a positive integer, got {trials!r}")
        return CampaignSpec(**{**self.__dict__, "trials": trials})

    def to_json(self) -> dict:
        return {"name": self.name, "experiment": self.experiment, "description": self.description,
                "seed": self.seed, "trials": self.trials, "config": str(self.config), "k": self.k,
                "max_steps": self.max_steps, "tables": list(self.tables),
                "aggregations": list(self.aggregations), "baseline_dims": self.baseline_dims,
                "holdout": self.holdout,
                "scorers": {k: str(v) for k, v in self.scorers.items()}, "overrides": self.overrides,
                "cells": [c.as_dict() | {"id": c.id} for c in self.cells], "source": self.source}


def trial_seed(campaign_seed: int, cell: Cell, index: int) -> int:
    """The episode seed of trial ``index`` of ``cell``: sha256 of "seed/task/condition/index",
    31 bits. Mode, gate and safety setting are left out on purpose: they pair."""
    digest = hashlib.sha256(f"{int(campaign_seed)}/{cell.task}/{cell.condition}/{int(index)}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def _int(where: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ValueError(f"{where}: expected an integer >= {lo}, got {value!r}")
    return value


def _axis(where: str, grid: dict, name: str, kind, choices=None) -> list:
    values = grid.get(name)
    if values is None:
        return [None]
    if not isinstance(values, list) or not values:
        raise ValueError(f"{where}: [grid] {name}: expected a non-empty list, got {values!r}")
    for v in values:
        if not isinstance(v, kind) or (kind is str and isinstance(v, bool)):
            raise ValueError(f"{where}: [grid] {name}: expected {kind.__name__} values, got {v!r}")
        if choices is not None and v not in choices:
            raise ValueError(f"{where}: [grid] {name}: {v!r} is not one of {sorted(choices)}")
    if len(set(values)) != len(values):
        raise ValueError(f"{where}: [grid] {name}: repeated values {values}")
    return values


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a spec file; any problem is a one-line ``ValueError`` naming the
    file and the key."""
    from reconvla_ur5.envs.conditions import load_condition
    from reconvla_ur5.envs.tasks import task_names

    path = Path(path)
    where = str(path)
    data = read_toml(path, "campaign spec")
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(_KEYS)}")
    for key in ("name", "experiment", "trials", "grid"):
        if key not in data:
            raise ValueError(f"{where}: missing key {key!r}")
    name = data["name"]
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{where}: name: expected letters, digits, '_', '-', '.', got {name!r}")
    experiment = data["experiment"]
    if experiment not in EXPERIMENTS:
        raise ValueError(f"{where}: experiment: expected one of {EXPERIMENTS}, got {experiment!r}")
    seed = _int(f"{where}: seed", data.get("seed", 0), 0)
    trials = _int(f"{where}: trials", data["trials"], 1)
    k = None if "k" not in data else _int(f"{where}: k", data["k"], 1)
    max_steps = None if "max_steps" not in data else _int(f"{where}: max_steps", data["max_steps"], 1)
    config = data.get("config", "../configs/sim.toml")
    if not isinstance(config, str) or "\x00" in config:  # NUL: Path.resolve's error would name no file
        raise ValueError(f"{where}: config: expected a path string, got {config!r}")
    try:
        config_path = (path.resolve().parent / config).resolve()
        found = config_path.is_file()
    except OSError as err:  # a name too long for the file system
        raise ValueError(f"{where}: config: {err.strerror}: {config!r}") from None
    if not found:  # repr when the name holds a newline: the message stays one line
        shown = config_path if str(config_path).isprintable() else repr(str(config_path))
        raise ValueError(f"{where}: config: {shown} not found")
    tables = data.get("tables", list(DEFAULT_TABLES[experiment]))
    if not isinstance(tables, list) or any(t not in TABLES for t in tables):
        raise ValueError(f"{where}: tables: expected a list of {TABLES}, got {tables!r}")
    aggregations = data.get("aggregations", list(DEFAULT_AGGREGATIONS))
    if (not isinstance(aggregations, list) or not aggregations or any(a not in AGGREGATIONS for a in aggregations)
            or len(set(aggregations)) != len(aggregations)):
        raise ValueError(f"{where}: aggregations: expected a non-empty list of distinct {AGGREGATIONS}, "
                         f"got {aggregations!r}")
    holdout = data.get("holdout")
    if holdout is not None and (not isinstance(holdout, str) or not _NAME.match(holdout) or holdout == name):
        raise ValueError(f"{where}: holdout: expected the name of another campaign, got {holdout!r}")
    baseline_dims = data.get("baseline_dims", "pose")
    if baseline_dims not in BASELINE_DIMS:
        raise ValueError(f"{where}: baseline_dims: expected one of {BASELINE_DIMS}, got {baseline_dims!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ValueError(f"{where}: description: expected a string")
    grid = data["grid"]
    if not isinstance(grid, dict):
        raise ValueError(f"{where}: grid: expected a table [grid]")
    bad = sorted(set(grid) - set(AXES))
    if bad:
        raise ValueError(f"{where}: [grid] unknown axis {bad}; expected some of {list(AXES)}")
    if "task" not in grid:
        raise ValueError(f"{where}: [grid] task: missing; expected a list of task names")
    tasks = _axis(where, grid, "task", str, set(task_names()))
    conditions = _axis(where, grid, "condition", str)
    for c in conditions:
        if c is not None:
            try:
                load_condition(c)
            except (ValueError, KeyError) as err:
                raise ValueError(f"{where}: [grid] condition: {err}") from None
    modes = _axis(where, grid, "mode", str, set(MODES))
    gates = _axis(where, grid, "smd_gate", bool)
    safety = _axis(where, grid, "safety", str, set(SAFETY_MODES))
    cells = tuple(Cell(t, c or "standard", m, g, s)
                  for t, c, m, g, s in itertools.product(tasks, conditions, modes, gates, safety))
    scorers_raw = data.get("scorers", {})
    if not isinstance(scorers_raw, dict):
        raise ValueError(f"{where}: scorers: expected a table [scorers] of name = folder")
    scorers = {}
    for key, folder in scorers_raw.items():
        if not _NAME.match(key) or not isinstance(folder, str) or "\x00" in folder:
            raise ValueError(f"{where}: [scorers] {key!r}: expected name = \"folder\"")
        scorers[key] = (path.resolve().parent / folder).resolve()
    overrides = data.get("overrides", {})
    if not isinstance(overrides, dict) or any(not isinstance(v, dict) for v in overrides.values()):
        raise ValueError(f"{where}: overrides: expected tables [overrides.SECTION] with key = value")
    bad = sorted(set(overrides) - set(OVERRIDABLE))
    if bad:
        raise ValueError(f"{where}: [overrides] {bad}: expected some of {list(OVERRIDABLE)}")
    return CampaignSpec(name=name, experiment=experiment, seed=seed, trials=trials, config=config_path,
                        cells=cells, source=str(path.resolve()), description=description, k=k,
                        max_steps=max_steps, tables=tuple(tables), aggregations=tuple(aggregations),
                        baseline_dims=baseline_dims, holdout=holdout, scorers=scorers,
                        overrides=overrides)
