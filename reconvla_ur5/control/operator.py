"""The operator channel: how a halted loop waits for a person, and what a panel can watch.

One :class:`OperatorChannel` is shared by the loop and whoever supervises it (the panel, the
CLI's stdin reader). Its parts, each typed:

* **observers** (openpi's subscriber idea): ``subscribe(StepObserver)`` is called with every
  :class:`~reconvla_ur5.control.records.StepRecord`, ``subscribe_decisions(DecisionObserver)``
  with every :class:`DecisionView` (the K candidates and the frames they came from). They run
  on the loop's thread, so they must only hand data over (a reference, an append), never wait.
* **the trial**: :meth:`~OperatorChannel.begin_trial` announces a :class:`Trial` (plain
  fields) with the :class:`~reconvla_ur5.robot.arm.Arm` and, on the twin, its
  :class:`SceneView`; a live view reads them together as :attr:`~OperatorChannel.trial_view`.
* **commands**: after an SMD halt the loop blocks in :meth:`~OperatorChannel.wait_for_decision`
  until :meth:`~OperatorChannel.resume` or :meth:`~OperatorChannel.abort` (an :class:`Answer`).
  While it runs, :meth:`~OperatorChannel.request` asks for a :class:`Request` (halt, pause,
  abort): motion stops at once through :attr:`~OperatorChannel.stop_motion` (the loop
  registers its arm's interrupt, so the servo stream ends within one control period), and the
  loop takes the request with :meth:`~OperatorChannel.take_request` at its next step to halt
  formally and wait.
* **labels**: :meth:`~OperatorChannel.label` records the operator's outcome for a trial; ``run``
  waits for it (:meth:`~OperatorChannel.wait_for_label`) after each trial when
  :attr:`~OperatorChannel.label_trials` is set.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol, Sequence, TypedDict

import numpy as np

from reconvla_ur5.control.records import StepRecord

if TYPE_CHECKING:  # the page process imports this module and needs no robot code
    import mujoco

    from reconvla_ur5.robot.arm import Arm


class Request(StrEnum):
    """What a supervisor may ask of a running loop: ``halt`` (stop motion now, wait for a
    confirmed resume), ``pause`` (stop, wait for resume) or ``abort`` (end the episode)."""

    HALT = "halt"
    PAUSE = "pause"
    ABORT = "abort"


class Answer(StrEnum):
    """How a wait for the operator ended."""

    RESUME = "resume"
    ABORT = "abort"
    TIMEOUT = "timeout"


class LoopStatus(StrEnum):
    """Where the loop is, as a live view shows it."""

    IDLE = "idle"
    RUNNING = "running"
    HALTED = "halted"
    LABELLING = "labelling"
    DONE = "done"


@dataclass(frozen=True)
class DecisionView:
    """One decision as a live view needs it: the TCP pose it was taken at (base frame,
    ``[x, y, z, rx, ry, rz]``), the K candidate chunks ``(K, H, 7)``, their CQR bounds (or
    ``None``), the chosen index (``None`` for ``mean``) and the frames by camera name."""

    step: int
    tcp_pose_base: np.ndarray
    actions: np.ndarray
    bounds: np.ndarray | None
    index: int | None
    images: dict


StepObserver = Callable[[StepRecord], None]
DecisionObserver = Callable[[DecisionView], None]


class Observers[T]:
    """Callbacks called in subscription order with each published item (on the publisher's
    thread)."""

    def __init__(self):
        self._callbacks: list[Callable[[T], None]] = []

    def subscribe(self, callback: Callable[[T], None]) -> None:
        self._callbacks.append(callback)

    def unsubscribe(self, callback: Callable[[T], None]) -> None:
        self._callbacks.remove(callback)

    def publish(self, item: T) -> None:
        for callback in self._callbacks:
            callback(item)


@dataclass(frozen=True)
class TrialPlace:
    """What the caller of an episode knows of its trial: ``index`` of ``total`` in the run and
    its episode ``name``."""

    index: int
    total: int
    name: str


@dataclass(frozen=True)
class Trial:
    """The running trial's plain fields: its place in the run, the cell (task, condition,
    selection mode, K), its seed and episode folder."""

    name: str
    index: int
    total: int
    task: str
    condition: str
    mode: str
    k: int
    seed: int
    folder: Path


class SceneView(Protocol):
    """What a live view reads of a simulated cell (the twin): its compiled MuJoCo model, the
    free objects' names and their poses ``(position (3,), quaternion wxyz (4,))``."""

    model: mujoco.MjModel

    @property
    def object_names(self) -> Sequence[str]: ...

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class TrialView:
    """The running trial as a live view may read it, announced as one object so that a reader
    never sees one trial's fields with another's arm: the :class:`Trial`, the arm (through its
    own API: status, unlock) and the twin's scene (``None`` on a real cell)."""

    trial: Trial
    arm: Arm
    scene: SceneView | None = None


class Label(TypedDict):
    """The operator's outcome for one trial, as the episode record stores it."""

    success: bool
    note: str
    labelled_at: str


class OperatorChannel:
    """Thread-safe hand-over between the loop and whoever supervises it (see the module
    docstring for its parts). ``status`` and ``halt_reason`` say where the loop is; ``latest``
    is the last step record; ``run_aborted`` is set by :meth:`abort_run`; ``closed`` once the
    operator is gone."""

    def __init__(self):
        self._cond = threading.Condition()
        self._answer: Answer | None = None
        self.status = LoopStatus.IDLE
        self.halt_reason: str | None = None
        self.resume_needs_confirmation = False
        self.latest: StepRecord | None = None
        self._steps: Observers[StepRecord] = Observers()
        self._decisions: Observers[DecisionView] = Observers()
        self._request: Request | None = None
        self.run_aborted = False
        self.trial_view: TrialView | None = None
        self.label_trials = False
        self._labels: dict[str, Label] = {}
        self.closed = False
        self.interrupted: int | None = None  # the signal, once interrupt() is called
        self.stop_motion: Callable[[], None] | None = None  # set by the loop: interrupts the servo stream

    # ------------------------------------------------------------------ observers
    def subscribe(self, callback: StepObserver) -> None:
        """``callback(record)`` is called (on the loop's thread) after every step."""
        self._steps.subscribe(callback)

    def unsubscribe(self, callback: StepObserver) -> None:
        self._steps.unsubscribe(callback)

    def publish(self, record: StepRecord) -> None:
        self.latest = record
        self._steps.publish(record)

    def subscribe_decisions(self, callback: DecisionObserver) -> None:
        """``callback(view)`` is called (on the loop's thread) after every decision."""
        self._decisions.subscribe(callback)

    def unsubscribe_decisions(self, callback: DecisionObserver) -> None:
        self._decisions.unsubscribe(callback)

    def publish_decision(self, view: DecisionView) -> None:
        self._decisions.publish(view)

    # ------------------------------------------------------------------ the trial
    def begin_trial(self, trial: Trial, *, arm: Arm, scene: SceneView | None = None) -> None:
        """What runs now, on which arm and (on the twin) in which scene, for a live view."""
        self.trial_view = TrialView(trial, arm, scene)

    # ------------------------------------------------------------------ commands
    def set_status(self, status: LoopStatus) -> None:
        """The loop's status; entering ``running`` drops requests made while none ran."""
        with self._cond:
            self.status = status
            if status == LoopStatus.RUNNING:
                self._request = None

    def request(self, what: Request | str) -> None:
        """Ask the running loop for ``what`` (a :class:`Request`) at its next step; motion
        stops at once. While the loop is halted only an abort means something: it answers
        the wait."""
        try:
            what = Request(what)
        except ValueError:
            raise ValueError(f"operator request: expected one of {tuple(r.value for r in Request)}, got {what!r}") from None
        with self._cond:
            if self.status == LoopStatus.HALTED:
                if what == Request.ABORT:
                    self._answer = Answer.ABORT
                    self._cond.notify_all()
                return
            self._request = what
        stop = self.stop_motion
        if stop is not None:
            stop()

    def take_request(self) -> Request | None:
        """The pending request, cleared (the loop calls this once per step)."""
        if self._request is None:  # the common case, without the lock
            return None
        with self._cond:
            what, self._request = self._request, None
            return what

    def abort_run(self) -> None:
        """Abort the running episode (or the halted one) and start no further episodes; the
        aborted trial may still be labelled."""
        self.run_aborted = True
        self.request(Request.ABORT)

    def close(self) -> None:
        """The operator is gone (panel closed, Ctrl-C): abort the run; waits for a decision
        end with ``abort``, waits for a label with ``None``."""
        with self._cond:
            self.closed = True
            self._cond.notify_all()
        self.abort_run()

    def interrupt(self, signum: int) -> None:
        """A signal came to a process whose loop runs off the main thread (``run --panel``),
        where no handler can raise in it: the loop ends its episode as if it had been
        interrupted there (``control.loop.Interrupted``), at its next step or from a wait, and
        no further episode starts."""
        self.interrupted = signum
        self.close()

    def resume(self) -> None:
        self._answer_with(Answer.RESUME)

    def abort(self) -> None:
        self._answer_with(Answer.ABORT)

    def _answer_with(self, answer: Answer) -> None:
        with self._cond:
            self._answer = answer
            self._cond.notify_all()

    def wait_for_decision(self, reason: str, timeout_s: float | None, keepalive: Callable[[], None] | None = None,
                          keepalive_period_s: float = 0.1, confirm_resume: bool = True) -> Answer:
        """Block until the operator resumes or aborts; ``timeout_s`` None/0 waits forever.
        ``keepalive()`` is called every ``keepalive_period_s`` meanwhile (the controller's
        watchdog must not mistake an operator's pause for a dead loop). ``confirm_resume``: a
        resume must be confirmed (after a halt; an operator's own pause needs none)."""
        deadline = None if not timeout_s else time.monotonic() + timeout_s
        with self._cond:
            self.status, self.halt_reason, self._answer = LoopStatus.HALTED, reason, None
            self.resume_needs_confirmation = bool(confirm_resume)
            while self._answer is None:
                if self.closed:
                    self._answer = Answer.ABORT
                    break
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return Answer.TIMEOUT
                if keepalive is not None:
                    keepalive()
                self._cond.wait(keepalive_period_s if remaining is None else min(remaining, keepalive_period_s))
            answer, self._answer = self._answer, None
            self.status = LoopStatus.RUNNING if answer == Answer.RESUME else LoopStatus.DONE
            return answer

    # ------------------------------------------------------------------ labels
    def label(self, trial: str, success: bool, note: str = "") -> Label:
        """The operator's outcome for trial ``trial`` (its episode name)."""
        entry = Label(success=bool(success), note=str(note),
                      labelled_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        with self._cond:
            self._labels[trial] = entry
            self._cond.notify_all()
        return entry

    def wait_for_label(self, trial: str, timeout_s: float | None = None) -> Label | None:
        """Block until trial ``trial`` is labelled (``None`` after ``timeout_s``, or once the
        channel is closed); ``status`` is ``labelling`` meanwhile."""
        deadline = None if not timeout_s else time.monotonic() + timeout_s
        with self._cond:
            self.status = LoopStatus.LABELLING
            while trial not in self._labels and not self.closed:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(0.1 if remaining is None else min(remaining, 0.1))
            return self._labels.get(trial)


def read_stdin_commands(channel: OperatorChannel, stream) -> threading.Thread:
    """A daemon thread that turns lines ``r``/``resume`` and ``a``/``abort`` into commands."""

    def run():
        for line in stream:
            word = line.strip().lower()
            if word in ("r", "resume"):
                channel.resume()
            elif word in ("a", "abort"):
                channel.abort()

    thread = threading.Thread(target=run, name="operator-stdin", daemon=True)
    thread.start()
    return thread
