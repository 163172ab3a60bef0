"""sim_bridge.model: what the loader adds to the upstream MJCF, and its validation."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mof_core import robot_model as rm
from sim_bridge.model import CAMERA_NAMES, SimModelConfig, camera_quat, load_model


def test_loader_adds_cameras_sites_sensors_and_velocity_limits() -> None:
    model = load_model(SimModelConfig(image_size=(64, 96)))
    for cam in CAMERA_NAMES:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0
    for ee in rm.EE_FRAMES.values():
        site = model.site(ee.name)
        assert model.body(site.bodyid[0]).name == ee.parent_body
        assert np.allclose(site.pos, ee.offset[:3, 3])
    for side in ("left", "right"):
        assert model.sensor(f"{side}_wrist_force").dim[0] == 3
        assert model.sensor(f"{side}_wrist_torque").dim[0] == 3
    for joint, limit in rm.JOINT_VELOCITY_LIMITS.items():
        assert model.numeric(f"vel_limit/{joint}").data[0] == pytest.approx(limit)
    assert model.vis.global_.offwidth >= 96 and model.vis.global_.offheight >= 64
    # The base can drive: the floor has friction, the wheels have a usable gain.
    assert model.geom("floor").condim[0] == 3 and model.geom("floor").friction[0] > 0.5
    wheel = model.actuator("left_wheel_act")
    assert wheel.gainprm[0] > 100 and wheel.ctrlrange[1] == pytest.approx(rm.JOINT_VELOCITY_LIMITS["left_wheel"])


def test_low_dimensional_model_has_no_cameras() -> None:
    assert load_model(SimModelConfig(cameras=())).ncam == 0


def test_left_fingers_are_mirrored_like_the_right() -> None:
    model = load_model(SimModelConfig(cameras=()))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    for side, prefix in (("left", "l"), ("right", "r")):
        link = model.body(f"link_{side}_arm_6").id
        rot = data.xmat[link].reshape(3, 3)
        local = [rot.T @ (data.xpos[model.body(f"ee_finger_{prefix}{k}").id] - data.xpos[link]) for k in (1, 2)]
        assert local[0][0] > 0 > local[1][0], side  # one finger on each side of the closing axis


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cameras": ("front",)}, "unknown camera"),
        ({"cameras": ("head", "head")}, "duplicates"),
        ({"image_size": (4, 84)}, "image_size"),
        ({"floor_friction": 0.0}, "floor_friction"),
        ({"timestep": 0.1}, "timestep"),
    ],
)
def test_config_rejects_bad_values(kwargs, match) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=match):
        SimModelConfig(**kwargs)


def test_missing_model_path_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_model(SimModelConfig(model_path=str(tmp_path / "rby1.xml")))


def test_camera_quat_looks_along_forward() -> None:
    quat = camera_quat(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    assert np.allclose(-rot[:, 2], [1, 0, 0]) and np.allclose(rot[:, 1], [0, 0, 1])


def test_loader_names_what_a_foreign_model_lacks(tmp_path) -> None:
    other = tmp_path / "other.xml"
    other.write_text('<mujoco><worldbody><body name="b"><freejoint name="j"/><geom size="0.1"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="world_j"):
        load_model(SimModelConfig(model_path=str(other)))
    robotish = tmp_path / "robotish.xml"
    robotish.write_text('<mujoco><worldbody><body name="base"><joint name="world_j" type="free"/><geom size="0.1"/>'
                        '</body></worldbody></mujoco>')  # fmt: skip
    with pytest.raises(ValueError, match=r"joints missing.*torso_0"):
        load_model(SimModelConfig(model_path=str(robotish)))
