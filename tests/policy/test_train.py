"""Demonstrations → training frames, and a short ``train-policy`` run on a synthetic set."""

import json
import shutil

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from reconvla_ur5.cli import main as cli_main
from reconvla_ur5.policy.compact import CompactFlowPolicy, resize_frame
from reconvla_ur5.policy.dataset import load_demos, split_episodes, write_synthetic_demos
from reconvla_ur5.policy.protocol import Observation
from reconvla_ur5.jobs.train_policy import main as train_main

TINY = ["--steps", "40", "--batch-size", "16", "--width", "32", "--expert-layers", "1",
        "--image-size", "32", "--holdout", "0.25", "--val-every", "20", "--eval-frames", "8",
        "--eval-k", "6", "--lr", "3e-3", "--warmup-steps", "5"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_synthetic_demos(tmp_path_factory.mktemp("demos") / "syn", episodes=4, length=12)


def test_decode_once_matches_lerobot_items(demos):
    frames = load_demos(demos, 64)
    assert len(frames) == 48 and frames.tasks[1] == "move the blue bin near the red cube"
    ds = LeRobotDataset("local/syn", root=demos, video_backend="pyav",
                        delta_timestamps={"action": [i / 10 for i in range(8)]})
    chunk, pad = frames.chunk_indices(np.arange(len(frames)), 8)
    assert pad.any() and not pad.all()
    for i in range(len(ds)):
        item = ds[i]
        assert np.array_equal(item["action"].numpy(), frames.action[chunk[i]]), i
        assert np.array_equal(item["action_is_pad"].numpy(), pad[i]), i
        assert np.array_equal(item["observation.state"].numpy(), frames.state[i])
        assert frames.tasks[frames.task_index[i]] == item["task"]
        for cam in ("scene", "wrist"):
            full = (item[f"observation.images.{cam}"] * 255).round().byte().permute(1, 2, 0).numpy()
            assert np.array_equal(resize_frame(full, 64), frames.images[cam][i]), (i, cam)


def test_bad_datasets_name_the_problem(demos, tmp_path):
    with pytest.raises(FileNotFoundError, match="meta/info.json"):
        load_demos(tmp_path / "missing", 64)
    for edit, message in ((lambda f: f.pop("observation.images.wrist"), "observation.images.wrist"),
                          (lambda f: f["observation.state"].update(shape=[7]),
                           r"'observation.state' must have shape \[8\]")):
        broken = tmp_path / f"broken{len(list(tmp_path.iterdir()))}"
        shutil.copytree(demos, broken)
        info = json.loads((broken / "meta" / "info.json").read_text())
        edit(info["features"])
        (broken / "meta" / "info.json").write_text(json.dumps(info))
        with pytest.raises(ValueError, match=message):
            load_demos(broken, 64)


def test_split_is_by_episode_and_seeded():
    eps = np.arange(20)
    train, held = split_episodes(eps, 0.1, seed=3)
    assert len(held) == 2 and set(train) | set(held) == set(eps) and not set(train) & set(held)
    assert np.array_equal(held, split_episodes(eps, 0.1, seed=3)[1])
    with pytest.raises(ValueError, match="holdout fraction"):
        split_episodes(eps, 1.0, seed=0)


def test_short_training_run_reduces_loss_and_writes_a_loadable_checkpoint(demos, tmp_path):
    out = tmp_path / "ckpt"
    assert train_main(["--dataset", str(demos), "--out", str(out), "--seed", "1", *TINY]) == 0
    log = json.loads((out / "train_log.json").read_text())
    assert len(log["loss"]) == 40 and log["episodes"]["held_out"] and log["seed"] == 1
    assert log["held_out_loss_final"] < 0.8 * log["held_out_loss_initial"]
    assert np.mean(log["loss"][-10:]) < np.mean(log["loss"][:5])
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ev = json.loads((out / "eval.json").read_text())
    assert ev["held_out"] and ev["k"] == 6 and ev["frames"] == 8
    e = ev["executed_action"]
    assert e["per_frame_min"]["mean"] <= e["per_frame_median"]["mean"] <= e["per_frame_max"]["mean"]
    policy = CompactFlowPolicy.from_checkpoint(out)
    assert policy.config.width == 32 and policy.config.image_size == 32
    # The stored statistics are those of the training episodes.
    frames = load_demos(demos, 32)
    train_rows = np.isin(frames.episode_index, log["episodes"]["train"])
    np.testing.assert_allclose(policy.normalizer.action_mean.numpy(),
                               frames.action[train_rows].mean(0), atol=1e-6)
    obs = Observation(images={c: np.zeros((128, 128, 3), np.uint8) for c in ("scene", "wrist")},
                      state=frames.state[0], instruction=frames.tasks[0])
    assert policy.sample(obs, 3, torch.Generator().manual_seed(0)).actions.shape == (3, 8, 7)


def test_cli_rejects_a_missing_dataset_without_writing(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli_main(["train-policy", "--dataset", str(tmp_path / "nope"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("train-policy:") and "nope" in err and "meta/info.json" in err
    assert not out.exists()


def test_an_interrupted_run_resumed_ends_bit_identical_to_an_uninterrupted_one(demos, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    from reconvla_ur5.policy import train as train_mod

    args = ["--dataset", str(demos), "--seed", "2", *TINY, "--checkpoint-every", "20"]
    straight = tmp_path / "straight"
    assert train_main([*args, "--out", str(straight)]) == 0
    assert (straight / "step-000020" / "model.safetensors").is_file()
    assert not (straight / "resume").exists()   # a finished run keeps no resume state

    real, calls = train_mod.Batcher.__call__, {"n": 0}

    def dies_at_step_25(self, idx, shift_px=0, gen=None):
        if shift_px:   # training batches (the held-out batch is built without shifts)
            calls["n"] += 1
            if calls["n"] == 25:
                raise KeyboardInterrupt
        return real(self, idx, shift_px, gen)

    cut = tmp_path / "cut"
    monkeypatch.setattr(train_mod.Batcher, "__call__", dies_at_step_25)
    with pytest.raises(KeyboardInterrupt):
        train_main([*args, "--out", str(cut)])
    monkeypatch.setattr(train_mod.Batcher, "__call__", real)
    assert json.loads((cut / "resume" / "state.json").read_text())["step"] == 20
    # Another run's arguments are refused, the same ones continue.
    assert train_main([*args[:-1], "10", "--out", str(cut), "--resume"]) == 2
    assert train_main([*args, "--out", str(cut), "--resume"]) == 0
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(cut / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    la, lb = (json.loads((d / "train_log.json").read_text()) for d in (straight, cut))
    assert la["loss"] == lb["loss"] and la["held_out_loss"] == lb["held_out_loss"]


def test_ema_weights_are_saved_and_differ_from_the_last_step(demos, tmp_path):
    from safetensors.torch import load_file

    base = ["--dataset", str(demos), "--seed", "4", *TINY]
    assert train_main([*base, "--out", str(tmp_path / "ema")]) == 0
    assert train_main([*base, "--ema", "0", "--out", str(tmp_path / "raw")]) == 0
    ema, raw = (load_file(str(tmp_path / d / "model.safetensors")) for d in ("ema", "raw"))
    w = "action_out_proj.weight"
    assert not torch.equal(ema[w], raw[w])
    # Same data, noise and steps: the average stays near the trained weights.
    assert float((ema[w] - raw[w]).abs().max()) < float(raw[w].abs().max())


def test_several_datasets_train_as_one_set(demos, tmp_path):
    from reconvla_ur5.policy.dataset import concat_demos

    other = write_synthetic_demos(tmp_path / "other", episodes=2, length=7, seed=5,
                                  tasks=("move the blue bin near the red cube", "a third instruction"))
    a, b = load_demos(demos, 32), load_demos(other, 32)
    both = concat_demos([a, b])
    assert len(both) == len(a) + len(b) and len(both.episodes()) == len(a.episodes()) + len(b.episodes())
    assert both.tasks == [*a.tasks, "a third instruction"]
    assert [both.tasks[i] for i in both.task_index[len(a):]] == [b.tasks[i] for i in b.task_index]
    # Chunks never cross from one set's last episode into the other's first.
    chunk, pad = both.chunk_indices(np.array([len(a) - 1]), 8)
    assert (chunk < len(a)).all() and pad[0, 1:].all()
    np.testing.assert_array_equal(both.images["wrist"][len(a):], b.images["wrist"])
    out = tmp_path / "ckpt"
    assert train_main(["--dataset", str(demos), str(other), "--out", str(out), "--seed", "1", *TINY]) == 0
    log = json.loads((out / "train_log.json").read_text())
    assert log["dataset"] == [str(demos), str(other)]
    assert sum(log["frames"].values()) == len(both)
