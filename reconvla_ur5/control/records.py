"""What the loop records: one :class:`StepRecord` per decision, one :class:`EpisodeResult`
per episode, written as JSON Lines plus a JSON summary (atomically: temp name, then rename).

Units are in the names: ``*_s`` seconds, ``*_ms`` milliseconds, poses ``[x, y, z, rx, ry, rz]``
in the base frame (m, rad). Non-finite numbers are written as ``null`` (JSON has no NaN).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from reconvla_ur5.files import json_safe, write_json_atomic

# Why a decision did not command its action (``StepRecord.event``).
EVENT_STALE_FRAME = "hold:stale_frame"
EVENT_NO_VALID_CANDIDATE = "hold:no_valid_candidate"
EVENT_REFUSED = "hold:refused_by_safety"
EVENT_POLICY_TIMEOUT = "hold:policy_timeout"
EVENT_SMD_HALT = "halt:smd"
EVENT_FAULT = "fault"
# Stops a panel asked for (reconvla_ur5.control.operator.OperatorChannel.request).
EVENT_OPERATOR_HALT = "halt:operator"
EVENT_OPERATOR_PAUSE = "pause:operator"
EVENT_OPERATOR_ABORT = "abort:operator"


@dataclass
class StepRecord:
    """One executed step: timings, every candidate's CQR bound and the chosen index (on steps
    that decided; ``None`` on steps running a queued action), the executed ``action``, SMD,
    the safety zone, the command sent and what the robot reported afterwards."""

    step: int
    robot_time_s: float
    mode: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    frame_age_s: dict[str, float] = field(default_factory=dict)
    cqr_bounds: list[float] | None = None
    chosen_index: int | None = None
    action: list[float] | None = None
    smd: float | None = None
    smd_threshold: float | None = None
    zone: str | None = None
    zone_reasons: list[str] = field(default_factory=list)
    event: str | None = None
    detail: str | None = None
    command: dict | None = None
    reported: dict | None = None

    def to_json(self) -> dict:
        return json_safe(asdict(self))


@dataclass
class EpisodeResult:
    """The outcome of one episode (one entry of ``summary.json``'s ``episodes``).

    ``operator_label`` is the operator's judgement of the trial (real-arm trials are
    labelled on the panel; ``success`` comes from it when nothing else judged the trial).
    ``scores`` aggregates the per-decision signals by ``max`` / ``mean`` / ``final``:
    ``cqr_chosen`` (the executed candidate's bound), ``cqr_min`` and ``smd``.
    """

    task: str
    condition: str
    mode: str
    seed: int
    success: bool | None
    halted_by_smd: bool
    protective_stop: bool
    steps: int
    end_reason: str
    halts: int = 0
    holds: int = 0
    smd_gate: bool | None = None
    safety_mode: str | None = None
    scores: dict[str, dict[str, float | None]] = field(default_factory=dict)
    ranges: dict[str, list[float | None]] = field(default_factory=dict)
    decision_ms: dict[str, float | None] = field(default_factory=dict)
    episode_dir: str | None = None
    operator_label: dict | None = None  # {"success", "note", "labelled_at"} from the panel

    def to_json(self) -> dict:
        return json_safe(asdict(self))


def aggregate(values) -> dict[str, float | None]:
    """``{"max", "mean", "final"}`` of the finite values (None when there are none)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"max": None, "mean": None, "final": None}
    return {"max": float(v.max()), "mean": float(v.mean()), "final": float(v[-1])}


class EpisodeWriter:
    """``steps.jsonl`` (one record per line, flushed as the episode runs, so a crash keeps the
    steps so far) and ``episode.json`` (the result, written last and atomically)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._steps = open(self.folder / "steps.jsonl", "w")

    def step(self, record: StepRecord) -> None:
        self._steps.write(json.dumps(record.to_json()) + "\n")
        self._steps.flush()

    def finish(self, result: EpisodeResult) -> None:
        self._steps.close()
        write_json_atomic(self.folder / "episode.json", result.to_json())

    def close(self) -> None:
        if not self._steps.closed:
            self._steps.close()
