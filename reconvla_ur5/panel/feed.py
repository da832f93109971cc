"""What the panel reads: a snapshot of the loop, handed over without ever blocking it.

The loop's thread calls :meth:`PanelFeed.on_record` / :meth:`PanelFeed.on_decision` (channel
subscribers). Each only stores a reference (a ``deque.append`` and an attribute write, both
atomic under the GIL): no lock, no copy, no I/O. The panel's snapshot thread takes what is
new at its own rate and the page process does every conversion (:func:`series`,
:func:`candidate_paths`), so a slow or absent browser cannot change the loop's timing.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from reconvla_ur5.control.operator import DecisionView, OperatorChannel
from reconvla_ur5.control.records import StepRecord


@dataclass(frozen=True)
class Series:
    """The plotted signals, one entry per step with a finite robot time (seconds)."""

    t_s: np.ndarray
    smd: np.ndarray
    smd_threshold: np.ndarray
    cqr_t_s: np.ndarray
    cqr_chosen: np.ndarray
    cqr_min: np.ndarray
    cqr_max: np.ndarray
    step_ms: np.ndarray
    period_ms: np.ndarray


def _finite(x) -> float:
    return float(x) if x is not None and math.isfinite(x) else math.nan


class PanelFeed:
    """The latest records and decision of an :class:`OperatorChannel`, for a live view.

    ``history`` steps are kept (600 = one minute at 10 Hz), each with its sequence number
    (``version`` is the last one), so a reader takes exactly the records it has not seen;
    ``decision_version`` grows with every decision."""

    def __init__(self, channel: OperatorChannel, history: int = 600):
        self.channel = channel
        self.records: deque = deque(maxlen=history)  # (sequence number, record)
        self.decision: DecisionView | None = None
        self.version = 0
        self.decision_version = 0
        channel.subscribe(self.on_record)
        channel.subscribe_decisions(self.on_decision)

    def on_record(self, record: StepRecord) -> None:
        self.records.append((self.version + 1, record))
        self.version += 1

    def on_decision(self, view: DecisionView) -> None:
        self.decision = view
        self.decision_version += 1

    def clear(self) -> None:
        """Forget the kept history (a new run starts)."""
        self.records.clear()

    def since(self, version: int) -> tuple[list, int]:
        """The kept records after sequence number ``version``, and the newest number."""
        items = list(self.records)  # one C-level copy: safe against the loop's appends
        return [r for n, r in items if n > version], (items[-1][0] if items else version)


def series(records) -> Series:
    """Plot arrays from step records (computed in the page process)."""
    recs = [r for r in records if r.robot_time_s is not None and math.isfinite(r.robot_time_s)]
    t = np.array([r.robot_time_s for r in recs], dtype=float)
    smd = np.array([_finite(r.smd) for r in recs], dtype=float)
    thr = np.array([_finite(r.smd_threshold) for r in recs], dtype=float)
    step = np.array([_finite(r.timings_ms.get("step")) for r in recs], dtype=float)
    period = np.full(len(recs), math.nan)
    if len(recs) > 1:
        period[1:] = np.diff(t) * 1e3
    ct, chosen, lo, hi = [], [], [], []
    for r in recs:
        if not r.cqr_bounds:
            continue
        b = np.array([_finite(v) for v in r.cqr_bounds])
        fin = b[np.isfinite(b)]
        if not fin.size:
            continue
        ct.append(r.robot_time_s)
        chosen.append(b[r.chosen_index] if r.chosen_index is not None else math.nan)
        lo.append(fin.min())
        hi.append(fin.max())
    return Series(t, smd, thr, np.array(ct), np.array(chosen), np.array(lo), np.array(hi), step, period)


def candidate_paths(view: DecisionView) -> np.ndarray:
    """TCP positions along each candidate chunk, ``(K, H+1, 3)`` in the base frame (m): the
    decision's TCP position, then each action's position delta added in turn."""
    actions = np.asarray(view.actions, dtype=float)
    start = np.asarray(view.tcp_pose_base, dtype=float)[:3]
    steps = np.cumsum(actions[:, :, :3], axis=1)
    return np.concatenate([np.broadcast_to(start, (actions.shape[0], 1, 3)), start + steps], axis=1)
