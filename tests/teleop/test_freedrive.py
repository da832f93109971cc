"""``record-demos --teleop freedrive``: the controller's teach mode, the operator's hand a push the
test applies through the twin of an in-process twin-server (the recorder a separate program
talking ur_rtde to it, as on an arm); the recorded actions are the motion the hand made."""

import time

import numpy as np
from support.arm_demos import Recorder
from support.cells import recording_cell_files
from support.twin_server import serve_in_process

from reconvla_ur5.policy.dataset import load_demos


def test_freedrive_records_the_hand_guided_motion(tmp_path):
    host, config = recording_cell_files(tmp_path)
    out = tmp_path / "demos"
    with serve_in_process(host) as twin:
        start_y = twin.receive.getActualTCPPose()[1]
        rec = Recorder.start(host, config, out, teleop="freedrive")
        try:
            rec.wait_for("ready:")
            assert twin.controller.teaching
            rec.keys("\n")
            rec.wait_for("recording")
            time.sleep(0.3)
            twin.apply_external_wrench([0.0, 20.0, 0.0])      # the operator pulls the tool along +y
            time.sleep(0.6)
            twin.clear_external_wrench()
            time.sleep(0.8)                                   # let go: the arm comes to rest
            rec.keys(" ")                                     # the gripper key works in freedrive
            time.sleep(0.4)
            rec.keys("\n")
            rec.wait_for("saving episode")
            assert rec.finish() == 0, "\n".join(rec.lines[-20:])
        finally:
            if rec.process.poll() is None:
                rec.process.kill()
        assert not twin.controller.teaching                   # the session's end left teach mode
        rest = np.array(twin.receive.getActualTCPPose())
        time.sleep(0.5)
        assert np.abs(np.array(twin.receive.getActualTCPPose())[:3] - rest[:3]).max() < 0.001   # holds
    demos = load_demos(out, 64)
    y = demos.state[:, 1]
    assert y[-1] - y[0] > 0.03 and y[0] >= start_y - 0.002    # moved by the hand, along +y
    assert np.ptp(demos.state[:, 2]) < 0.02                   # gravity compensated: it did not sag
    # Each action is the motion to the next frame's state: they add up to the path.
    np.testing.assert_allclose(demos.state[0, :3] + demos.action[:-1, :3].sum(axis=0), demos.state[-1, :3], atol=1e-4)
    assert np.abs(demos.action[-4:, :3]).max() < 0.002        # at rest after the push
    assert demos.action[0, 6] == 0.0 and demos.action[-1, 6] == 1.0
