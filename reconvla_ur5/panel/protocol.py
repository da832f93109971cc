"""What crosses between the robot process and the page process, all plain picklable data.

The robot process (:class:`~reconvla_ur5.panel.server.Panel`, beside the loop) sends one
:class:`Snapshot` per panel update down one pipe; the page process
(:mod:`reconvla_ur5.panel.page`, the viser server and its browsers) sends one
:class:`Command` per operator action up another. The loop never waits on either: it hands
its records to :class:`~reconvla_ur5.panel.feed.PanelFeed` and the panel's threads do the rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from reconvla_ur5.control.operator import Answer, LoopStatus, Request

# Operator actions (page → robot), each checked again on the robot side before it acts: the
# loop's own requests and answer, and the panel's start, unlock and label.
HALT, PAUSE, ABORT, RESUME = Request.HALT, Request.PAUSE, Request.ABORT, Answer.RESUME
START, UNLOCK, LABEL = "start", "unlock", "label"
ACTIONS = (START, HALT, PAUSE, RESUME, ABORT, UNLOCK, LABEL)
# A recording session's press (page → robot, ``record-demos --panel``): ``{"event", "label"}``,
# checked by ``RecordingSession.submit``.
SESSION = "session"
# What the page reports about itself (page → robot).
READY, FAILED, CLIENTS, REFUSED = "_ready", "_failed", "_clients", "_refused"
# What one Start may run (docs/operator-guide.md): a longer series is a campaign. K's maximum
# is the configuration's (``control.config.MAX_K``, in ``PageOptions.max_k``).
MAX_EPISODES = 1000
MAX_SEED = 2**31 - 1


@dataclass(frozen=True)
class RunSettings:
    """What a Start runs: task, shift condition, selection mode, K, episodes, first seed."""

    task: str = "wipes_near_red_cup"
    condition: str = "standard"
    mode: str = "cqr"
    k: int = 10
    episodes: int = 1
    seed: int = 0


@dataclass(frozen=True)
class Choices:
    """The options the controls offer."""

    tasks: tuple[str, ...]
    conditions: tuple[str, ...]
    modes: tuple[str, ...] = ("default", "random", "mean", "cqr")


@dataclass(frozen=True)
class PageOptions:
    """How the page process serves: bind, token, which controls (K up to ``max_k``), title."""

    host: str
    port: int
    token: str | None
    require_token: bool
    settings: RunSettings
    choices: Choices
    run_controls: bool
    title: str
    max_k: int
    recording: bool = False  # the recording page (panel/recording_page.py) instead of the run's


@dataclass(frozen=True)
class TwinGeom:
    """One primitive of the twin's table or an object, in its body's frame."""

    parent: str  # "table" or an object name
    kind: str    # box | cylinder | sphere
    size: tuple[float, ...]  # MuJoCo's geom_size (half sizes)
    rgb: tuple[int, int, int]
    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]


@dataclass
class Snapshot:
    """The loop as the page shows it, sent at the panel's update rate.

    ``records``: the step records since the previous snapshot (``cleared``: a new run
    started, forget the plotted history); ``decision``: the latest decision when it changed;
    ``robot``: robot mode, safety mode, protective stop (or ``robot_error``); ``unlock``:
    whether an unlock is allowed now and why not; ``trial``: the running trial's plain fields
    with ``next_setup`` resolved; ``twin``: the new twin's scene when a trial brought one
    (``twin_id`` names the current one, ``None`` without a twin) and ``objects`` its
    object poses ``{name: (position, wxyz)}``; ``replies``: notifications answering commands,
    ``(client_id, title, text, colour)``."""

    records: list = field(default_factory=list)
    cleared: bool = False
    decision: object | None = None
    loop: str = LoopStatus.IDLE
    halt_reason: str | None = None
    resume_needs_confirmation: bool = False
    run_error: str | None = None
    robot: dict = field(default_factory=dict)
    unlock: tuple[bool, str] = (False, "")
    trial: dict | None = None
    twin_id: int | None = None
    twin: tuple[TwinGeom, ...] | None = None
    objects: dict = field(default_factory=dict)
    replies: list = field(default_factory=list)


@dataclass(frozen=True)
class Command:
    """An operator action from browser ``client_id`` (or a page report, ``_``-prefixed)."""

    client_id: int
    action: str
    payload: dict = field(default_factory=dict)


@dataclass
class RecordingSnapshot:
    """A recording session as its page shows it (``record-demos --panel``): ``status`` the
    session's :class:`~reconvla_ur5.teleop.session.SessionStatus` as a dict, ``tasks`` the
    set's task names in order, ``images`` each camera's latest frame ``{name: (H, W, 3)
    uint8}`` when it is new, ``replies`` as in :class:`Snapshot`."""

    status: dict
    tasks: tuple[str, ...]
    images: dict = field(default_factory=dict)
    replies: list = field(default_factory=list)
