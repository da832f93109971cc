"""Writing a demonstration set leaves the calling thread's scheduling as it was.

SVT-AV1 (LeRobot's video encoder), run as root, makes the calling thread SCHED_FIFO 99 —
LeRobot encodes a one-camera episode in the calling thread — and every thread started after
it inherits that: a test run hung when the panel's, the loop's and Mesa's threads all ran
real-time on two cores. Each case runs in a fresh thread, so what other tests left behind
does not matter."""

import contextlib
import os
import threading

import numpy as np

from reconvla_ur5.policy.dataset import ACTION_KEY, IMAGE_KEY, STATE_KEY, demo_features, scheduling_kept


def _write_one_camera_set(root, guard) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = demo_features(cameras=("scene",), image_hw=(32, 32))
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=10, root=root, robot_type="ur5",
                               features=features, use_videos=True, video_backend="pyav")
    for i in range(3):
        ds.add_frame({IMAGE_KEY.format(camera="scene"): np.full((32, 32, 3), 40 * i, np.uint8),
                      STATE_KEY: np.zeros(8, np.float32), ACTION_KEY: np.zeros(7, np.float32),
                      "task": "move the red cube near the blue bin"})
    with guard():
        ds.save_episode()
    with guard():
        ds.finalize()


def _policy_after(work) -> int:
    seen = []

    def run():
        work()
        seen.append(os.sched_getscheduler(0))  # 0: this thread

    thread = threading.Thread(target=run)
    thread.start()
    thread.join(120)
    assert seen, "the work did not finish"
    return seen[0]


def test_scheduling_kept_around_lerobot_video_encoding(tmp_path):
    if os.geteuid() == 0:  # the hazard itself: only root may take SCHED_FIFO
        assert _policy_after(lambda: _write_one_camera_set(tmp_path / "bare", contextlib.nullcontext)) == os.SCHED_FIFO
    assert _policy_after(lambda: _write_one_camera_set(tmp_path / "kept", scheduling_kept)) == os.SCHED_OTHER
