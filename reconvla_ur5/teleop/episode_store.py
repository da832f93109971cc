"""A demonstration set on disk that grows one whole episode at a time.

``root`` is a LeRobotDataset v3 (``policy.dataset.demo_features``: what the twin's
``record-demos`` writes, so training, calibration and SMD read both) plus ``summary.json``
(every saved episode: task, instruction, frames, how it was driven, the operator's label).

Each :meth:`EpisodeStore.commit` is atomic: the set is copied to ``ROOT.staging``, the episode
is added and the dataset finalized there, then the copy replaces ``root`` by two renames
(``root`` → ``ROOT.previous``, staging → ``root``). A crash or Ctrl-C at any point leaves
``root`` as it was before the episode, or with it, never half-written; :meth:`open` finishes
or rolls back an interrupted swap. The episode in progress lives in memory until it is
committed, so discarding it writes nothing.

:meth:`EpisodeStore.save` commits in a worker process, one episode after the other, while
the arm goes on: encoding an episode's videos takes seconds, which the servo stream cannot
wait for, and LeRobot's encoder may make its calling thread real-time (``scheduling_kept``),
which must not happen beside the servo thread. :meth:`close` waits for every save.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import os
import shutil
import signal
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

from reconvla_ur5.conventions import CAMERAS
from reconvla_ur5.files import write_json_atomic
from reconvla_ur5.policy.dataset import FPS, ROBOT_TYPE, demo_features, scheduling_kept

SUMMARY = "summary.json"
SOURCE = "arm"   # summary["source"]: recorded on an arm (or the twin-server), not by the twin's expert
# The save shares the recording computer with the servo stream and ur_rtde's threads: one
# encoder thread, and the worker niced (_prepare_worker), so the stream keeps its core.
ENCODER_THREADS = 1
WORKER_NICE = 10
PR_SET_PDEATHSIG = 1   # <linux/prctl.h>


class EpisodeStore:
    """The set at ``root``; :meth:`open` makes or resumes it."""

    def __init__(self, root: Path, summary: dict, image_hw: tuple[int, int], fps: int):
        self.root, self.summary, self.image_hw, self.fps = root, summary, image_hw, fps
        self._lock = threading.Lock()
        self._worker: ProcessPoolExecutor | None = None
        self._pending: list[Future] = []

    @classmethod
    def open(cls, root: str | Path, *, resume: bool, image_hw: tuple[int, int] = (128, 128), fps: int = FPS,
             command: str = "") -> EpisodeStore:
        """A new set at ``root`` (which must not exist), or with ``resume`` the existing one
        recorded by this class. ``ValueError`` (one line) otherwise."""
        root = Path(root).resolve()
        staging, previous = _siblings(root)
        if not root.exists() and previous.exists():   # killed between the two renames of a commit
            os.replace(previous, root)
        if staging.exists():                          # a commit that did not finish: its episode is lost
            shutil.rmtree(staging)
        if previous.exists():
            shutil.rmtree(previous)
        if root.exists():
            path = root / SUMMARY
            summary = json.loads(path.read_text()) if path.is_file() else {}
            if summary.get("source") != SOURCE:
                raise ValueError(f"--out: {root} exists and is not a set recorded on an arm by record-demos "
                                 f"({path} has no \"source\": \"{SOURCE}\"); choose another folder")
            if not resume:
                raise ValueError(f"--out: {root} exists ({len(summary['episodes'])} episodes); pass --resume to add "
                                 "episodes to it")
            if summary["fps"] != fps or tuple(summary["image_hw"]) != tuple(image_hw):
                raise ValueError(f"--out: {root} holds {summary['image_hw']} frames at {summary['fps']} fps; "
                                 f"this session records {list(image_hw)} at {fps} fps")
            return cls(root, summary, tuple(summary["image_hw"]), fps)
        summary = {"source": SOURCE, "command": command, "fps": fps, "image_hw": list(image_hw),
                   "robot_type": ROBOT_TYPE, "episodes": []}
        return cls(root, summary, tuple(image_hw), fps)

    @property
    def episodes(self) -> list[dict]:
        with self._lock:
            return list(self.summary["episodes"])

    def counts(self) -> dict[str, int]:
        """Saved episodes per task name."""
        out: dict[str, int] = {}
        for ep in self.episodes:
            out[ep["task"]] = out.get(ep["task"], 0) + 1
        return out

    @property
    def saving(self) -> int:
        """Episodes handed to :meth:`save` and not yet on disk."""
        with self._lock:
            return sum(not f.done() for f in self._pending)

    def start_worker(self) -> None:
        """Start the worker process and its imports (LeRobot's dataset code brings transformers:
        seconds) before the first episode ends, so that its save does not wait for them."""
        if self._worker is None:
            self._worker = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_prepare_worker)
            self._worker.submit(os.getpid)   # the pool starts its process on the first task

    def save(self, frames: list[dict], task: str, instruction: str, info: dict) -> Future:
        """:meth:`commit` in the worker process; the future's result is the episode's index.
        The summary here is updated when the episode is on disk."""
        self.start_worker()
        future = self._worker.submit(_commit, self.root, self.image_hw, self.fps, self.summary.get("command", ""),
                                     frames, task, instruction, info)
        future.add_done_callback(self._saved)
        with self._lock:
            self._pending.append(future)
        return future

    def _saved(self, future: Future) -> None:
        if future.exception() is None:
            summary = json.loads((self.root / SUMMARY).read_text())
            with self._lock:
                self.summary = summary

    def close(self) -> list[BaseException]:
        """Wait for every :meth:`save`; returns the errors of those that failed."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None
        with self._lock:
            errors = [f.exception() for f in self._pending if f.exception() is not None]
            self._pending = []
        return errors

    def commit(self, frames: list[dict], task: str, instruction: str, info: dict) -> int:
        """Add one episode (``frames``: ``observation.state``, ``action`` and
        ``observation.images.<camera>`` per frame) atomically; returns its dataset index."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if not frames:
            raise ValueError("an episode needs at least one frame")
        staging, previous = _siblings(self.root)
        if staging.exists():
            shutil.rmtree(staging)
        index = len(self.episodes)
        repo_id = f"local/{self.root.name}"
        if self.root.exists():
            shutil.copytree(self.root, staging)
            dataset = LeRobotDataset.resume(repo_id, root=staging, video_backend="pyav", encoder_threads=ENCODER_THREADS)
        else:
            dataset = LeRobotDataset.create(repo_id=repo_id, fps=self.fps, root=staging, robot_type=ROBOT_TYPE,
                                            use_videos=True, video_backend="pyav", encoder_threads=ENCODER_THREADS,
                                            features=demo_features(CAMERAS, self.image_hw))
        try:
            for frame in frames:
                dataset.add_frame({**frame, "task": instruction})
            with scheduling_kept():
                dataset.save_episode()
        finally:
            with scheduling_kept():
                dataset.finalize()
        record = {"task": task, "instruction": instruction, "dataset_episode_index": index, "frames": len(frames),
                  "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **info}
        summary = {**self.summary, "episodes": [*self.episodes, record]}
        write_json_atomic(staging / SUMMARY, summary)
        if self.root.exists():
            os.replace(self.root, previous)
        os.replace(staging, self.root)
        if previous.exists():
            shutil.rmtree(previous)
        self.summary = summary
        return index


def _prepare_worker() -> None:
    """The worker ignores SIGINT — Ctrl-C in a terminal signals the whole process group, and the
    session ends through its own handler, waiting for the saves — ends with the recorder, runs
    below its priority and imports the writer."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A recorder killed outright (SIGKILL, a crash) cannot shut the pool down: the kernel then
    # sends this worker SIGTERM (Linux's PR_SET_PDEATHSIG), so it does not linger holding the
    # set; a commit it was in is rolled back by the next open.
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    os.nice(WORKER_NICE)
    import lerobot.datasets.lerobot_dataset  # noqa: F401


def _commit(root: Path, image_hw, fps: int, command: str, frames: list[dict], task: str, instruction: str,
            info: dict) -> int:
    """One :meth:`EpisodeStore.commit` from the set's state on disk (the worker's side)."""
    store = EpisodeStore.open(root, resume=True, image_hw=tuple(image_hw), fps=fps, command=command)
    return store.commit(frames, task, instruction, info)


def _siblings(root: Path) -> tuple[Path, Path]:
    return root.with_name(root.name + ".staging"), root.with_name(root.name + ".previous")
