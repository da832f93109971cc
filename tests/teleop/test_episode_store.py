"""The arm's demonstration set: whole episodes, atomically; read by LeRobot and by the project's loader."""

import json
import os
import shutil

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from reconvla_ur5.policy.dataset import demo_features, load_demos, recorded_seeds
from reconvla_ur5.teleop.episode_store import SUMMARY, EpisodeStore


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [{"observation.state": rng.normal(size=8).astype(np.float32),
             "action": rng.normal(scale=0.01, size=7).astype(np.float32),
             "observation.images.scene": np.full((128, 128, 3), 20 * i % 255, np.uint8),
             "observation.images.wrist": np.full((128, 128, 3), 200, np.uint8)} for i in range(n)]


def test_episodes_commit_and_read_back(tmp_path):
    root = tmp_path / "set"
    store = EpisodeStore.open(root, resume=False, command="record-demos ...")
    f1 = frames(12, 1)
    assert store.commit(f1, "a_task", "Move a near b", {"mode": "teleop:keyboard", "label": "clean"}) == 0
    assert not (tmp_path / "set.staging").exists() and not (tmp_path / "set.previous").exists()
    store = EpisodeStore.open(root, resume=True)
    assert store.commit(frames(7, 2), "b_task", "Move b near c", {"mode": "freedrive"}) == 1
    assert store.counts() == {"a_task": 1, "b_task": 1}
    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")
    assert (ds.num_episodes, ds.num_frames) == (2, 19)
    for key, spec in demo_features().items():
        assert ds.features[key]["shape"] == tuple(spec["shape"]) and ds.features[key]["dtype"] == spec["dtype"]
    np.testing.assert_allclose(ds[3]["observation.state"].numpy(), f1[3]["observation.state"])
    demos = load_demos(root, 64)
    assert demos.tasks == ["Move a near b", "Move b near c"] and len(demos) == 19
    np.testing.assert_allclose(demos.action[:12], np.stack([f["action"] for f in f1]))
    summary = json.loads((root / SUMMARY).read_text())
    assert [e["label"] for e in summary["episodes"][:1]] == ["clean"] and summary["source"] == "arm"
    assert recorded_seeds(root) == {}       # no twin scenes: nothing for the closed-loop seed check


def test_refusals(tmp_path):
    root = tmp_path / "set"
    EpisodeStore.open(root, resume=False).commit(frames(3), "t", "Move", {})
    with pytest.raises(ValueError, match="--resume"):
        EpisodeStore.open(root, resume=False)
    with pytest.raises(ValueError, match=r"holds \[128, 128\] frames at 10 fps"):
        EpisodeStore.open(root, resume=True, image_hw=(64, 64))
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(ValueError, match="not a set recorded on an arm"):
        EpisodeStore.open(other, resume=True)
    with pytest.raises(ValueError, match="at least one frame"):
        EpisodeStore.open(root, resume=True).commit([], "t", "Move", {})


def test_an_interrupted_commit_leaves_the_set_as_it_was_or_with_the_episode(tmp_path):
    root = tmp_path / "set"
    EpisodeStore.open(root, resume=False).commit(frames(5), "t", "Move", {})
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    # Killed while the staging copy was being written: the copy is dropped.
    shutil.copytree(root, tmp_path / "set.staging")
    (tmp_path / "set.staging" / SUMMARY).write_text("{half")
    store = EpisodeStore.open(root, resume=True)
    assert not (tmp_path / "set.staging").exists() and len(store.episodes) == 1
    # Killed between the two renames: root is gone, the previous set is put back.
    os.replace(root, tmp_path / "set.previous")
    store = EpisodeStore.open(root, resume=True)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    assert LeRobotDataset("local/set", root=root, video_backend="pyav").num_episodes == 1


def test_saves_run_in_a_worker_in_order(tmp_path):
    root = tmp_path / "set"
    store = EpisodeStore.open(root, resume=False)
    store.start_worker()
    futures = [store.save(frames(4, i), f"t{i}", f"Move {i}", {}) for i in range(3)]
    assert store.close() == []
    assert [f.result() for f in futures] == [0, 1, 2]
    assert store.counts() == {"t0": 1, "t1": 1, "t2": 1} and store.saving == 0
    ds = LeRobotDataset("local/set", root=root, video_backend="pyav")
    assert ds.num_episodes == 3 and [ds.meta.episodes[i]["tasks"][0] for i in range(3)] == ["Move 0", "Move 1", "Move 2"]
