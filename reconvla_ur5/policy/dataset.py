"""Demonstrations (LeRobotDataset v3) → in-memory training frames and action chunks.

Why decode once: reading items through ``LeRobotDataset.__getitem__`` with pyav seeks and
decodes per item (≈7 ms for two 128² cameras on these machines), far too slow to feed a
training step of 64 frames on one core. Each video file is instead decoded front to back
once, every frame resized to the policy's input size, and frames are matched to the
parquet rows by timestamp with the same nearest-frame rule and tolerance LeRobot uses.
Action chunks follow LeRobot's ``delta_timestamps`` semantics: steps past the episode end
repeat its last action and are flagged as padding (``action_is_pad``).
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from reconvla_ur5.conventions import (
    ACTION_DIM,
    ACTION_NAMES,
    CAMERAS,
    STATE_DIM,
    STATE_NAMES,
)
from reconvla_ur5.policy.compact_config import resize_frame

IMAGE_KEY = "observation.images.{camera}"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s
# Every demonstration set, the twin's expert's and an arm's: one frame per 10 Hz decision.
FPS = 10
ROBOT_TYPE = "ur5"


@contextmanager
def scheduling_kept():
    """Restore the calling thread's scheduling policy afterwards, around LeRobot's video
    encoding (``save_episode``, ``finalize``). SVT-AV1, LeRobot's encoder, run as root makes
    the calling thread SCHED_FIFO 99, and every thread started after it inherits that; in a
    process that goes on to run the loop, torch and the panel, real-time threads contending
    for the interpreter lock starved each other until the test run hung."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if os.sched_getscheduler(0) != policy or os.sched_getparam(0) != param:
            os.sched_setscheduler(0, policy, param)


def demo_features(cameras: tuple[str, ...] = CAMERAS, image_hw: tuple[int, int] = (128, 128)) -> dict:
    """The LeRobotDataset v3 features of a demonstration set (names, shapes, dtypes), for
    ``LeRobotDataset.create``: every recorder writes these, so one loader reads them all."""
    features = {IMAGE_KEY.format(camera=c): {"dtype": "video", "shape": (*image_hw, 3),
                                             "names": ["height", "width", "channels"]}
                for c in cameras}
    features[STATE_KEY] = {"dtype": "float32", "shape": (STATE_DIM,), "names": list(STATE_NAMES)}
    features[ACTION_KEY] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)}
    return features


@dataclass
class DemoFrames:
    """All frames of a demonstration set, in dataset order.

    ``images[camera]`` is ``(N, S, S, 3)`` uint8 (already at the policy's input size),
    ``state`` ``(N, 8)``, ``action`` ``(N, 7)`` float32; ``episode_index``, ``frame_index``,
    ``task_index`` ``(N,)`` int64; ``tasks[task_index]`` is the instruction text;
    ``episode_end[i]`` is one past the last global index of frame i's episode.
    """

    images: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    episode_index: np.ndarray
    frame_index: np.ndarray
    task_index: np.ndarray
    tasks: list[str]
    episode_end: np.ndarray

    def __len__(self) -> int:
        return len(self.state)

    def chunk_indices(self, idx: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Global indices ``(B, horizon)`` of each frame's action chunk and its pad mask."""
        want = np.asarray(idx)[:, None] + np.arange(horizon)[None, :]
        end = self.episode_end[np.asarray(idx)][:, None]
        return np.minimum(want, end - 1), want >= end

    def episodes(self) -> np.ndarray:
        return np.unique(self.episode_index)


def _check_features(info_path: Path, features: dict, cameras: tuple[str, ...]) -> None:
    for cam in cameras:
        key = IMAGE_KEY.format(camera=cam)
        if key not in features:
            have = sorted(k for k in features if k.startswith("observation.images."))
            raise ValueError(f"{info_path}: features lack camera {key!r} (the policy needs "
                             f"cameras {list(cameras)}; the dataset has {have})")
        if features[key]["dtype"] != "video":
            raise ValueError(f"{info_path}: feature {key!r} must have dtype 'video', "
                             f"got {features[key]['dtype']!r}")
    for key, width in ((STATE_KEY, STATE_DIM), (ACTION_KEY, ACTION_DIM)):
        if key not in features:
            raise ValueError(f"{info_path}: features lack {key!r} (float32, shape [{width}])")
        if tuple(features[key]["shape"]) != (width,):
            raise ValueError(f"{info_path}: feature {key!r} must have shape [{width}], "
                             f"got {list(features[key]['shape'])}")


def _decode_file(path: Path, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of one video file, resized: timestamps ``(F,)`` s and ``(F, S, S, 3)`` uint8."""
    stamps, frames = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            stamps.append(float(frame.pts * stream.time_base))
            frames.append(resize_frame(frame.to_ndarray(format="rgb24"), size))
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], np.stack(frames)[order]


def load_demos(root: str | Path, image_size: int,
               cameras: tuple[str, ...] = CAMERAS) -> DemoFrames:
    """Read a LeRobotDataset v3 folder fully into memory (frames resized to ``image_size``)."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{root}: not a LeRobotDataset v3 folder (no meta/info.json)")
    # Checked before LeRobot opens it: LeRobot's own errors on a mismatch are cast errors.
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{info_path}: not valid JSON ({err})") from None
    if info.get("codebase_version") != "v3.0":
        raise ValueError(f"{info_path}: codebase_version must be 'v3.0' (LeRobotDataset v3), "
                         f"got {info.get('codebase_version')!r}")
    _check_features(info_path, info.get("features", {}), cameras)
    # Imported here: lerobot's dataset stack is heavy and only this path needs it.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    cols = ds.hf_dataset.with_format("numpy")[:]
    state = np.asarray(cols[STATE_KEY], dtype=np.float32).reshape(-1, STATE_DIM)
    action = np.asarray(cols[ACTION_KEY], dtype=np.float32).reshape(-1, ACTION_DIM)
    for key, arr in ((STATE_KEY, state), (ACTION_KEY, action)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{root}: column {key!r} holds NaN or infinite values")
    episode_index = np.asarray(cols["episode_index"], dtype=np.int64).reshape(-1)
    frame_index = np.asarray(cols["frame_index"], dtype=np.int64).reshape(-1)
    task_index = np.asarray(cols["task_index"], dtype=np.int64).reshape(-1)
    timestamp = np.asarray(cols["timestamp"], dtype=np.float64).reshape(-1)
    n = len(state)

    task_table = ds.meta.tasks
    tasks = [""] * len(task_table)
    for text, row in task_table.iterrows():
        tasks[int(row["task_index"])] = str(text)

    # Rows of one episode are contiguous in LeRobot's storage; episode_end is the row after.
    episode_end = np.empty(n, dtype=np.int64)
    boundaries = np.flatnonzero(np.diff(episode_index)) + 1
    starts = np.concatenate([[0], boundaries])
    ends = np.concatenate([boundaries, [n]])
    for s, e in zip(starts, ends, strict=True):
        episode_end[s:e] = e

    images = {}
    for cam in cameras:
        key = IMAGE_KEY.format(camera=cam)
        out = np.empty((n, image_size, image_size, 3), dtype=np.uint8)
        decoded: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
        for s, e in zip(starts, ends, strict=True):
            ep = int(episode_index[s])
            path = root / ds.meta.get_video_file_path(ep, key)
            if path not in decoded:
                decoded = {path: _decode_file(path, image_size)}  # files are read in order
            stamps, frames = decoded[path]
            query = float(ds.meta.episodes[ep][f"videos/{key}/from_timestamp"]) + timestamp[s:e]
            pos = np.clip(np.searchsorted(stamps, query), 1, len(stamps) - 1)
            nearest = np.where(np.abs(stamps[pos - 1] - query) <= np.abs(stamps[pos] - query),
                               pos - 1, pos)
            gap = np.abs(stamps[nearest] - query)
            if np.any(gap >= TIMESTAMP_TOLERANCE_S):
                raise ValueError(f"{path}: episode {ep} has frames {gap.max():.4f} s away from "
                                 f"their timestamps (tolerance {TIMESTAMP_TOLERANCE_S} s)")
            out[s:e] = frames[nearest]
        images[cam] = out
    return DemoFrames(images, state, action, episode_index, frame_index, task_index, tasks,
                      episode_end)


def concat_demos(parts: list[DemoFrames]) -> DemoFrames:
    """Several demonstration sets as one: episodes renumbered in order, instructions merged by text."""
    if len(parts) == 1:
        return parts[0]
    tasks: list[str] = []
    for part in parts:
        tasks += [t for t in part.tasks if t not in tasks]
    episode, task, end = [], [], []
    offset_ep = offset_row = 0
    for part in parts:
        episode.append(part.episode_index - part.episode_index.min() + offset_ep if len(part) else part.episode_index)
        task.append(np.array([tasks.index(t) for t in part.tasks], dtype=np.int64)[part.task_index])
        end.append(part.episode_end + offset_row)
        offset_ep = int(episode[-1].max()) + 1 if len(part) else offset_ep
        offset_row += len(part)
    return DemoFrames({c: np.concatenate([p.images[c] for p in parts]) for c in parts[0].images},
                      np.concatenate([p.state for p in parts]), np.concatenate([p.action for p in parts]),
                      np.concatenate(episode), np.concatenate([p.frame_index for p in parts]),
                      np.concatenate(task), tasks, np.concatenate(end))


def recorded_seeds(root: str | Path) -> dict[str, list[int]]:
    """Scene seeds per task of a ``record-demos`` set (its ``summary.json``; every attempt,
    recorded or not, since a failed attempt's scene was seen too). ``{}`` without a summary;
    a set recorded on an arm has no twin scenes, so none of its episodes has a seed."""
    path = Path(root) / "summary.json"
    if not path.is_file():
        return {}
    seeds: dict[str, list[int]] = {}
    for ep in json.loads(path.read_text()).get("episodes", []):
        if "seed" in ep:
            seeds.setdefault(ep["task"], []).append(int(ep["seed"]))
    return {t: sorted(set(v)) for t, v in seeds.items()}


def split_episodes(episodes: np.ndarray, holdout_fraction: float,
                   seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Split episode ids into (train, held-out) — by episode, never by frame."""
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"holdout fraction must be in [0, 1), got {holdout_fraction}")
    rng = np.random.default_rng(seed)
    shuffled = rng.permutation(np.asarray(episodes))
    n_hold = int(round(holdout_fraction * len(shuffled)))
    if holdout_fraction > 0 and len(shuffled) >= 2:
        n_hold = max(1, n_hold)
    if n_hold >= len(shuffled):
        raise ValueError(f"holdout fraction {holdout_fraction} leaves no training episode "
                         f"out of {len(shuffled)}")
    return np.sort(shuffled[n_hold:]), np.sort(shuffled[:n_hold])


def write_synthetic_demos(root: str | Path, episodes: int = 4, length: int = 20, seed: int = 0,
                          tasks: tuple[str, ...] = ("move the red cube near the blue bin",
                                                    "move the blue bin near the red cube"),
                          fps: int = 10) -> Path:
    """A small structured demonstration set with the sim cell's features (for tests).

    The TCP moves in straight 10 Hz steps from a random start towards a goal that depends
    on the task; the scene image shows a bright square at the TCP's (x, y) and the wrist
    image's colour encodes the task, so the images carry the information the action needs.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id=f"local/{Path(root).name}", fps=fps, root=root,
                               robot_type="ur5", features=demo_features(), use_videos=True,
                               video_backend="pyav")
    goals = [np.array([0.5, 0.2, 0.15]), np.array([0.3, -0.2, 0.25])]
    for ep in range(episodes):
        task = ep % len(tasks)
        pos = rng.uniform([0.3, -0.3, 0.1], [0.6, 0.3, 0.3])
        for i in range(length):
            target = pos + 0.25 * (goals[task % len(goals)] - pos)
            grip = float(i >= length // 2)
            scene = np.zeros((128, 128, 3), np.uint8)
            u, v = int(np.clip((pos[0] - 0.2) * 250, 0, 112)), int(np.clip((pos[1] + 0.35) * 170, 0, 112))
            scene[u:u + 16, v:v + 16] = (255, 200, 50)
            wrist = np.full((128, 128, 3), (60 + 150 * task, 80, 200 - 150 * task), np.uint8)
            state = np.array([*pos, 0.0, 0.0, 0.0, 1.0, grip], np.float32)
            action = np.array([*(target - pos), 0.0, 0.0, 0.0, grip], np.float32)
            ds.add_frame({IMAGE_KEY.format(camera="scene"): scene,
                          IMAGE_KEY.format(camera="wrist"): wrist,
                          STATE_KEY: state, ACTION_KEY: action, "task": tasks[task]})
            pos = target
        with scheduling_kept():
            ds.save_episode()
    with scheduling_kept():
        ds.finalize()
    return Path(root)
