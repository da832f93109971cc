"""Action-instability baselines from EU-VLA (Valle et al. 2025).

Over a window of the last ``window`` executed actions ``a_t`` (7-D, ``reconvla_ur5.conventions``):

* ``A-PI`` (position instability)     = mean |Δa|
* ``A-VI`` (velocity instability)     = mean |Δ²a| / 2
* ``A-AI`` (acceleration instability) = mean |Δ³a| / 4

``Δ`` is the finite difference along time; the mean runs over all differences in the window
and all selected action components (element-wise absolute values). Higher = less stable.

EU-VLA's *token-based* metrics (built on the probabilities of discrete action tokens) do not
exist for π0: it is a flow-matching policy with continuous actions and no token
distribution, so they are not applicable and this module deliberately offers no surrogate;
report them as "n/a".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import finite_matrix

MIN_ACTIONS = 4  # Δ³ needs four actions


@dataclass(frozen=True)
class ActionInstability:
    """The three EU-VLA action-instability values of one window (field names as printed:
    ``a_pi`` ↔ A-PI, ``a_vi`` ↔ A-VI, ``a_ai`` ↔ A-AI)."""
    a_pi: float
    a_vi: float
    a_ai: float

    def as_dict(self) -> dict[str, float]:
        return {"A-PI": self.a_pi, "A-VI": self.a_vi, "A-AI": self.a_ai}


def _window_values(w: np.ndarray) -> ActionInstability:
    d1 = np.diff(w, n=1, axis=0)
    d2 = np.diff(w, n=2, axis=0)
    d3 = np.diff(w, n=3, axis=0)
    return ActionInstability(float(np.abs(d1).mean()), float(np.abs(d2).mean() / 2),
                             float(np.abs(d3).mean() / 4))


def _checked(executed_actions, window: int, dims) -> np.ndarray:
    a = finite_matrix("executed_actions", executed_actions, min_rows=MIN_ACTIONS)
    if int(window) != window or window < MIN_ACTIONS:
        raise ValueError(f"window must be an integer >= {MIN_ACTIONS}; got {window!r}")
    return a if dims is None else a[:, dims]


def action_instability(executed_actions, window: int = 8, dims=None) -> ActionInstability:
    """A-PI, A-VI, A-AI over the last ``window`` rows of ``executed_actions`` (T, 7), T ≥ 4
    (fewer than ``window`` rows: all of them). ``dims`` optionally selects components
    (e.g. ``slice(0, 6)`` to leave out the gripper); default all."""
    a = _checked(executed_actions, window, dims)
    return _window_values(a[-int(window):])


def action_instability_series(executed_actions, window: int = 8, dims=None) -> np.ndarray:
    """The three values after every executed step, (T, 3) columns A-PI, A-VI, A-AI; step t
    uses rows ``max(0, t−window+1) … t``; rows before the fourth action are NaN (undefined).
    Aggregate per episode with :func:`reconvla_ur5.reliability.metrics.aggregate` after
    dropping those rows."""
    a = _checked(executed_actions, window, dims)
    out = np.full((a.shape[0], 3), np.nan)
    for t in range(MIN_ACTIONS - 1, a.shape[0]):
        v = _window_values(a[max(0, t - int(window) + 1):t + 1])
        out[t] = (v.a_pi, v.a_vi, v.a_ai)
    return out
