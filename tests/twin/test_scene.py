"""Scene: MuJoCo and Pinocchio share the URDF's kinematics; cell layout; rendering."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from reconvla_ur5.conventions import CAMERAS
from reconvla_ur5.robot import ur5
from reconvla_ur5.twin import constants as C
from reconvla_ur5.twin.scene import TCP_SITE, ObjectSpec, SceneOptions, build_scene
from reconvla_ur5.twin.twin import Twin

CUBE = ObjectSpec("cube", "box", (0.02, 0.02, 0.02), 0.1, (0.8, 0.1, 0.1, 1.0), (0.45, 0.0, 0.02))
CAN = ObjectSpec("can", "cylinder", (0.03, 0.05), 0.2, (0.1, 0.1, 0.8, 1.0), (0.55, 0.15, 0.05), yaw_rad=0.3)


@pytest.fixture(scope="module")
def model():
    return build_scene([CUBE, CAN])


def _pin():
    pmodel = pin.buildModelFromUrdf(str(ur5.urdf_path()))
    return pmodel, pmodel.createData()


def test_tool0_matches_pinocchio_at_random_configurations(model):
    pmodel, pdata = _pin()
    f_tool0, f_base = pmodel.getFrameId("tool0"), pmodel.getFrameId("base")
    data = mujoco.MjData(model)
    qadr = [model.joint(n).qposadr[0] for n in ur5.JOINT_NAMES]
    b_tool0, b_base_link = model.body("tool0").id, model.body("base_link").id
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, 6)
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        pin.framesForwardKinematics(pmodel, pdata, q)
        # Pinocchio's world is the URDF's base_link (world_joint is the identity).
        oMt = pdata.oMf[f_tool0].copy()
        r_bl = data.xmat[b_base_link].reshape(3, 3)
        p_rel = r_bl.T @ (data.xpos[b_tool0] - data.xpos[b_base_link])
        r_rel = r_bl.T @ data.xmat[b_tool0].reshape(3, 3)
        np.testing.assert_allclose(p_rel, oMt.translation, atol=1e-9)
        np.testing.assert_allclose(r_rel, oMt.rotation, atol=1e-9)
        # The scene's world frame is the URDF's `base` frame (UR's Base).
        bMt = pdata.oMf[f_base].inverse() * oMt
        np.testing.assert_allclose(data.xpos[b_tool0], bMt.translation, atol=1e-9)
        np.testing.assert_allclose(data.xmat[b_tool0].reshape(3, 3), bMt.rotation, atol=1e-9)


def test_joint_limits_are_the_urdf_ones(model):
    ranges = np.array([model.joint(n).range for n in ur5.JOINT_NAMES])
    np.testing.assert_allclose(ranges[:, 1], [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi], atol=1e-9)
    np.testing.assert_allclose(ranges[:, 0], -ranges[:, 1])
    from reconvla_ur5.twin.controller import ProtectiveStopLimits

    np.testing.assert_allclose(ProtectiveStopLimits().joint_upper_rad, ranges[:, 1], atol=1e-9)  # protective-stop defaults
    np.testing.assert_allclose(ProtectiveStopLimits().joint_lower_rad, ranges[:, 0], atol=1e-9)


def test_home_pose_points_down_above_the_table(model):
    data = mujoco.MjData(model)
    data.qpos[[model.joint(n).qposadr[0] for n in ur5.JOINT_NAMES]] = C.HOME_Q_RAD
    mujoco.mj_kinematics(model, data)
    site = model.site(TCP_SITE).id
    np.testing.assert_allclose(data.site_xpos[site], [0.45, 0.0, 0.30], atol=1e-3)
    np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-3)


def test_objects_are_named_free_bodies_that_rest_on_the_table(model):
    twin = Twin(model)
    assert sorted(twin.object_names) == ["can", "cube"]
    twin.sleep(0.5)
    pos, quat = twin.object_pose("can")
    np.testing.assert_allclose(pos, [0.55, 0.15, 0.05], atol=2e-3)
    np.testing.assert_allclose(abs(quat[0]), np.cos(0.15), atol=1e-3)
    assert twin.in_contact("cube", "world")  # the table is a world geom
    twin.set_object_pose("cube", [0.4, -0.2, 0.1])
    twin.sleep(0.5)
    assert twin.object_pose("cube")[0][2] == pytest.approx(0.02, abs=2e-3)
    with pytest.raises(ValueError, match="no object named"):
        twin.object_pose("nope")
    # A bad pose in reset changes nothing (checked before the reset).
    before = twin.data.qpos.copy()
    with pytest.raises(ValueError, match="finite"):
        twin.reset(object_poses={"cube": ([0.4, 0.0, 0.02], [1, 0, 0, 0]), "can": ([0.5, float("nan"), 0.05], [1, 0, 0, 0])})
    np.testing.assert_array_equal(twin.data.qpos, before)
    twin.reset(object_poses={"cube": ([0.35, 0.1, 0.02], [0, 0, 0, 2])})  # quaternion normalised
    pos, quat = twin.object_pose("cube")
    np.testing.assert_allclose(pos, [0.35, 0.1, 0.02])
    np.testing.assert_allclose(quat, [0, 0, 0, 1])
    assert twin.sim_time_s == 0.0


def test_cameras_render_128_rgb_and_offsets_move_the_view(model):
    twin = Twin(model)
    frames = {cam: twin.render(cam) for cam in CAMERAS}
    for frame in frames.values():
        assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
        assert frame.std() > 10  # a picture, not a blank
    assert not np.array_equal(frames["scene"], frames["wrist"])
    moved = Twin(build_scene([CUBE, CAN], SceneOptions(scene_camera_offset_euler_deg=(0, 5, 0),
                                                       light_diffuse_scale=0.5)))
    assert np.abs(moved.render("scene").astype(int) - frames["scene"]).mean() > 5
    with pytest.raises(ValueError, match="camera"):
        twin.render("top")
    twin.close()
    moved.close()


@pytest.mark.parametrize("kwargs, match", [
    (dict(shape="sphere"), "shape"),
    (dict(size=(0.02, 0.02)), "size"),
    (dict(mass_kg=0.0), "mass_kg"),
    (dict(pos=(0.4, float("nan"), 0.02)), "pos"),
    (dict(rgba=(1, 0, 0)), "rgba"),
])
def test_bad_object_specs_are_refused(kwargs, match):
    fields = dict(name="x", shape="box", size=(0.02, 0.02, 0.02), mass_kg=0.1, rgba=(1, 0, 0, 1), pos=(0.4, 0, 0.02))
    fields.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ObjectSpec(**fields)


def test_duplicate_or_reserved_object_names_are_refused():
    with pytest.raises(ValueError, match="unique"):
        build_scene([CUBE, CUBE])
    with pytest.raises(ValueError, match="reserved"):
        build_scene([ObjectSpec("table", "box", (0.02, 0.02, 0.02), 0.1, (1, 0, 0, 1), (0.4, 0, 0.02))])


def test_render_from_another_thread_then_close(model):
    import threading

    twin = Twin(model)
    frames = []
    worker = threading.Thread(target=lambda: frames.append(twin.render("scene")))
    worker.start()
    worker.join()
    np.testing.assert_array_equal(frames[0], twin.render("scene"))  # same state, same picture
    twin.close()  # frees a context first bound in the (finished) worker thread
