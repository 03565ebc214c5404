"""Forward kinematics and Jacobians against roboticstoolbox-python (an independent DH code).

Puma560 (standard DH) and Panda (modified DH, with a tool transform) from the toolbox's own
model zoo, and one bat wing chain (shoulder to the tip of digit 3) rebuilt as a ``DHRobot``
from the DH constants of the built-in skeleton: poses and geometric Jacobians agree to 1e-9.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kinematics.dh import DHJoint, dh_chain
from kinematics.skeletons import bat_wing
from kinematics.transforms import inverse

rtb = pytest.importorskip("roboticstoolbox")
sm = pytest.importorskip("spatialmath")

TOLERANCE = 1e-9


def _tree_from_robot(robot):
    joints = []
    convention = "modified" if robot.mdh else "standard"
    for i, link in enumerate(robot.links):
        if link.isrevolute:
            row = DHJoint(f"j{i}", "revolute", link.offset, link.d, link.a, link.alpha, convention=convention)
        else:
            row = DHJoint(f"j{i}", "prismatic", link.theta, link.offset, link.a, link.alpha, convention=convention)
        joints.append(row)
    return dh_chain(joints, base=robot.base.A, tool=robot.tool.A)


def _configurations(robot, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    random = rng.uniform(-np.pi, np.pi, size=(count, robot.n))
    named = [robot.qz] + [getattr(robot, name) for name in ("qr", "qn", "qs") if hasattr(robot, name)]
    return np.vstack([np.array(named, dtype=np.float64), random])


@pytest.mark.parametrize("model", ["Puma560", "Panda"])
def test_toolbox_robot_pose_and_jacobian(model):
    robot = getattr(rtb.models.DH, model)()
    tree = _tree_from_robot(robot)
    assert bool(tree.is_modified[: robot.n].all()) == bool(robot.mdh)
    q = _configurations(robot, 8, seed=1)
    ours = tree.forward_kinematics(torch.from_numpy(q), frames=["tool"])[:, 0].numpy()
    reference = np.stack([robot.fkine(qi).A for qi in q])
    np.testing.assert_allclose(ours, reference, rtol=0, atol=TOLERANCE)
    jac = tree.frame_jacobian(torch.from_numpy(q), "tool").numpy()
    np.testing.assert_allclose(jac, np.stack([robot.jacob0(qi) for qi in q]), rtol=0, atol=TOLERANCE)
    _, point_jac = tree.point_jacobian(torch.from_numpy(q), ["tool"])
    np.testing.assert_allclose(point_jac[:, 0].numpy(), jac[:, :3], rtol=0, atol=TOLERANCE)


def test_toolbox_robot_batched_shapes_and_float32():
    robot = rtb.models.DH.Puma560()
    tree = _tree_from_robot(robot)
    q = torch.from_numpy(_configurations(robot, 6, seed=2)).reshape(2, 5, robot.n)
    poses = tree.forward_kinematics(q)
    assert poses.shape == (2, 5, tree.n_frames, 4, 4)
    tool = tree.to(torch.float32).forward_kinematics(q.float(), frames=["tool"])[..., 0, :, :]
    assert tool.dtype == torch.float32
    reference = np.stack([robot.fkine(qi).A for qi in q.reshape(-1, robot.n).numpy()]).reshape(2, 5, 4, 4)
    np.testing.assert_allclose(tool.numpy(), reference, rtol=0, atol=1e-5)


WING_ROWS = ["shoulder_R_flap", "shoulder_R_abduction", "shoulder_R_rotation", "elbow_R_flexion", "wrist_R_flexion",
             "cmc3_R_spread", "cmc3_R_flexion", "mcp3_R_flexion", "ip3_R_flexion"]


def test_bat_wing_chain_as_dhrobot():
    tree = bat_wing("R")
    rows = {j.name: (j, link) for link in tree.links() for j in link.joints}
    humerus = rows[WING_ROWS[0]][1]
    links = []
    for name in WING_ROWS:
        row = rows[name][0]
        qlim = None if not np.isfinite([row.lower, row.upper]).all() else [row.lower, row.upper]
        links.append(rtb.RevoluteDH(d=row.d, a=row.a, alpha=row.alpha, offset=row.theta, qlim=qlim))
    roll, pitch, yaw = humerus.origin_rpy  # URDF rpy: Rz(yaw) Ry(pitch) Rx(roll)
    base = sm.SE3(*humerus.origin_xyz) * sm.SE3.Rz(yaw) * sm.SE3.Ry(pitch) * sm.SE3.Rx(roll)
    robot = rtb.DHRobot(links, base=base, name="bat wing R, digit 3")

    rng = np.random.default_rng(3)
    q = rng.uniform(-1.2, 1.2, size=(6, tree.n_joints))
    q[:, :3] = rng.uniform(-5, 5, size=(6, 3))  # the shoulder's translation
    wing = [tree.joint_index(name) for name in WING_ROWS]
    poses = tree.forward_kinematics(torch.from_numpy(q), frames=["shoulder_R_z", "ip3_R_flexion"])
    relative = (inverse(poses[:, 0]) @ poses[:, 1]).numpy()
    np.testing.assert_allclose(relative, np.stack([robot.fkine(qi[wing]).A for qi in q]), rtol=0, atol=TOLERANCE)

    # world Jacobian of the digit-3 tip frame, expressed in the shoulder frame, wing joints only
    jac = tree.frame_jacobian(torch.from_numpy(q), "ip3_R_flexion").numpy()[:, :, wing]
    rot = poses[:, 0, :3, :3].numpy().transpose(0, 2, 1)
    local = np.concatenate([rot @ jac[:, :3], rot @ jac[:, 3:]], axis=1)
    np.testing.assert_allclose(local, np.stack([robot.jacob0(qi[wing]) for qi in q]), rtol=0, atol=TOLERANCE)
