"""mof_core.robot_model: model path resolution, constants read off the model, and MuJoCo and
Pinocchio agreeing on the kinematics (frames and Jacobians) of the same file."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mof_core import robot_model as rm

REPO_ROOT = Path(__file__).resolve().parents[2]


def test_resolve_explicit_file_dir_env_and_default(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("MOF_RBY1_MODEL", raising=False)
    monkeypatch.delenv("MENAGERIE_ROOT", raising=False)
    assert rm.resolve_model_path() == rm.DEFAULT_MODEL_PATH
    mjcf = tmp_path / "robot.xml"
    mjcf.write_text("<mujoco/>")
    assert rm.resolve_model_path(mjcf) == mjcf
    menagerie = tmp_path / "menagerie"
    (menagerie / "rainbow_robotics_rby1").mkdir(parents=True)
    (menagerie / "rainbow_robotics_rby1" / "rby1.xml").write_text("<mujoco/>")
    assert rm.resolve_model_path(menagerie) == menagerie / "rainbow_robotics_rby1" / "rby1.xml"
    monkeypatch.setenv("MENAGERIE_ROOT", str(menagerie))
    assert rm.resolve_model_path() == menagerie / "rainbow_robotics_rby1" / "rby1.xml"
    monkeypatch.setenv("MOF_RBY1_MODEL", str(mjcf))  # the env variable wins over Menagerie
    assert rm.resolve_model_path() == mjcf


def test_default_model_ships_inside_the_package_and_loads(monkeypatch) -> None:
    """The default needs nothing outside the repository: it lies under mof_core/, names only
    meshes beside it, and MuJoCo and Pinocchio both build the full robot from it."""
    import mujoco

    monkeypatch.delenv("MOF_RBY1_MODEL", raising=False)
    monkeypatch.delenv("MENAGERIE_ROOT", raising=False)
    package_dir = Path(rm.__file__).resolve().parent
    path = rm.resolve_model_path()
    assert path.is_relative_to(package_dir) and path.is_relative_to(REPO_ROOT)
    for licence in ("LICENSE", "NOTICE", "README.md"):
        assert (package_dir / "assets" / "rby1a" / licence).is_file()
    for mesh in re.findall(r'file="([^"]+)"', path.read_text()):
        assert (path.parent / mesh).resolve().is_relative_to(package_dir), mesh
    model = mujoco.MjModel.from_xml_path(str(path))
    assert (model.nq, model.nv, model.nu) == (35, 34, 26)
    assert model.nmesh > 800
    pin_model = rm.build_pinocchio_model()
    assert pin_model.nq == 35 and pin_model.existFrame("left_ee") and pin_model.existFrame("right_ee")


def test_decimated_meshes_leave_the_physics_alone() -> None:
    """The shipped model's decimated meshes (a ``# decimated`` first line) are used by no colliding
    geom, and no body takes its mass or inertia from its meshes: so masses, inertias and contact
    geometry are upstream's (mof_core/assets/rby1a/README.md has the measurements)."""
    import mujoco

    path = rm.DEFAULT_MODEL_PATH
    xml = path.read_text()
    model = mujoco.MjModel.from_xml_path(str(path))
    assert xml.count("<body") == xml.count("<inertial") == model.nbody - 1  # every body but the world
    # MuJoCo names a mesh without a name attribute after its file (the case throughout this file)
    assert not re.search(r"<mesh\b[^>]*\bname=", xml)
    mesh_files = {Path(file).stem: file for file in re.findall(r'<mesh\b[^>]*?file="([^"]+)"', xml)}
    assert len(mesh_files) == model.nmesh
    decimated = {name for name, file in mesh_files.items() if (path.parent / file).read_text().startswith("# decimated")}
    assert len(decimated) > 100  # the check below is about real files
    colliding = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, int(model.geom_dataid[g]))
        for g in range(model.ngeom)
        if (model.geom_contype[g] or model.geom_conaffinity[g]) and model.geom_dataid[g] >= 0
    }
    assert colliding and not (colliding & decimated), sorted(colliding & decimated)[:5]


def test_built_package_carries_the_model(tmp_path) -> None:
    """What setup.py installs (colcon without --symlink-install, pip) holds the model: build the
    package into a fresh folder and load the default model from there, in a process that imports
    only the built copy."""
    build = tmp_path / "build"
    subprocess.run(
        [sys.executable, "setup.py", "-q", "build", "--build-base", str(build)],
        cwd=REPO_ROOT, check=True, capture_output=True,
    )  # fmt: skip
    lib = build / "lib"
    probe = (
        "import mujoco, pathlib, sys\n"
        "from mof_core import robot_model as rm\n"
        "path = rm.resolve_model_path()\n"
        "assert path.is_relative_to(pathlib.Path(sys.argv[1]).resolve()), path\n"
        "print(mujoco.MjModel.from_xml_path(str(path)).nu)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MOF_RBY1_MODEL", "MENAGERIE_ROOT")}
    env["PYTHONPATH"] = str(lib)
    out = subprocess.run(
        [sys.executable, "-c", probe, str(lib)], cwd=tmp_path, env=env, check=True, capture_output=True, text=True
    )
    assert out.stdout.split() == ["26"]


def test_missing_model_names_every_option(tmp_path, monkeypatch) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        rm.resolve_model_path(tmp_path / "nope.xml")
    with pytest.raises(FileNotFoundError, match="Menagerie"):
        rm.resolve_model_path(tmp_path)  # a directory without the robot
    monkeypatch.delenv("MOF_RBY1_MODEL", raising=False)
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    monkeypatch.setattr(rm, "DEFAULT_MODEL_PATH", tmp_path / "missing.xml")
    with pytest.raises(FileNotFoundError) as err:
        rm.resolve_model_path()
    text = str(err.value)
    for option in ("explicit path", "$MOF_RBY1_MODEL", "$MENAGERIE_ROOT", "missing.xml", "Nothing is downloaded"):
        assert option in text


def test_joint_groups_and_limits() -> None:
    assert len(rm.ACTUATED_JOINTS) == 22 and len(set(rm.ACTUATED_JOINTS)) == 22
    assert rm.COMMAND_JOINTS[-2:] == ("left_gripper", "right_gripper")
    assert set(rm.JOINT_VELOCITY_LIMITS) == set(rm.ACTUATED_JOINTS + rm.WHEEL_JOINTS)
    assert all(0.5 < v < 7.0 for v in rm.JOINT_VELOCITY_LIMITS.values())
    assert set(rm.HOME_POSITIONS) == set(rm.ACTUATED_JOINTS)


def test_home_pose_is_where_its_doc_says() -> None:
    """HOME_POSITIONS, by the Pinocchio model's forward kinematics in the base frame: tool centres
    at (0.5, ±0.22, 0.92) m pointing down (R = diag(1, -1, -1)), shoulders 0.17 m ahead, 1.22 m high."""
    import pinocchio as pin

    model = rm.build_pinocchio_model()
    data = model.createData()
    q = pin.neutral(model)
    for name, value in rm.HOME_POSITIONS.items():
        q[model.joints[model.getJointId(name)].idx_q] = value
    pin.framesForwardKinematics(model, data, q)
    base = data.oMf[model.getFrameId("base")]
    for side, y in (("left", 0.22), ("right", -0.22)):
        ee = base.actInv(data.oMf[model.getFrameId(rm.EE_FRAMES[side].name)])
        np.testing.assert_allclose(ee.translation, [0.5, y, 0.92], atol=1e-3)
        np.testing.assert_allclose(ee.rotation, np.diag([1.0, -1.0, -1.0]), atol=1e-3)
        shoulder = base.actInv(data.oMf[model.getFrameId(f"link_{side}_arm_0")])
        np.testing.assert_allclose(shoulder.translation, [0.17, y, 1.22], atol=5e-3)


def test_wheel_geometry_is_read_off_the_model() -> None:
    radius, separation = rm.wheel_geometry_from_model()
    assert radius == pytest.approx(rm.WHEEL_RADIUS, abs=1e-6)
    assert separation == pytest.approx(rm.WHEEL_SEPARATION, abs=1e-6)


def test_ee_frame_spec_validates() -> None:
    with pytest.raises(ValueError, match="4x4"):
        rm.EEFrameSpec("x", "b", np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="SO"):
        rm.EEFrameSpec("x", "b", bad)
    spec = rm.EE_FRAMES["left"]
    with pytest.raises(ValueError):
        spec.offset[0, 0] = 5.0  # read-only


def _random_state(model, rng):  # type: ignore[no-untyped-def]
    qpos = model.qpos0.copy()
    for j in range(model.njnt):
        adr = model.jnt_qposadr[j]
        if model.jnt_type[j] == 0:  # free
            qpos[adr : adr + 3] = rng.uniform(-1, 1, 3)
            quat = rng.normal(size=4)
            qpos[adr + 3 : adr + 7] = quat / np.linalg.norm(quat)
        else:
            lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-3.0, 3.0)
            qpos[adr] = rng.uniform(lo, hi)
    return qpos, rng.normal(size=model.nv)


def test_mujoco_and_pinocchio_agree_on_frames_and_jacobians() -> None:
    import mujoco
    import pinocchio as pin

    from sim_bridge.model import load_model

    pmodel = rm.build_pinocchio_model()
    assert pmodel.names[1] == "root_joint" and pmodel.nq == 35 and pmodel.nv == 34
    pdata = pmodel.createData()
    # The simulator's model (with the sites the loader adds) against Pinocchio's frames.
    mmodel = load_model()
    mdata = mujoco.MjData(mmodel)
    rng = np.random.default_rng(0)
    jp, jr = np.zeros((3, mmodel.nv)), np.zeros((3, mmodel.nv))
    for _ in range(5):
        qpos, qvel = _random_state(mmodel, rng)
        mdata.qpos[:] = qpos
        mujoco.mj_forward(mmodel, mdata)
        q = rm.qpos_mujoco_to_pinocchio(qpos)
        v = rm.qvel_mujoco_to_pinocchio(qpos, qvel)
        pin.computeJointJacobians(pmodel, pdata, q)
        pin.updateFramePlacements(pmodel, pdata)
        for ee in rm.EE_FRAMES.values():
            sid = mmodel.site(ee.name).id
            fid = pmodel.getFrameId(ee.name)
            oMf = pdata.oMf[fid]
            assert np.allclose(oMf.translation, mdata.site_xpos[sid], atol=1e-9)
            assert np.allclose(oMf.rotation, mdata.site_xmat[sid].reshape(3, 3), atol=1e-9)
            jac = pin.getFrameJacobian(pmodel, pdata, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            mujoco.mj_jacSite(mmodel, mdata, jp, jr, sid)
            # The same end-effector twist from each library's own velocity convention.
            assert np.allclose(jac @ v, np.concatenate([jp @ qvel, jr @ qvel]), atol=1e-8)
        for body in ("link_torso_5", "link_head_2", "link_right_arm_3"):
            bid = mmodel.body(body).id
            assert np.allclose(pdata.oMf[pmodel.getFrameId(body)].translation, mdata.xpos[bid], atol=1e-9)
