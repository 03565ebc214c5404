"""DH rows and kinematic trees: analytic known values, gradients, Jacobians and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from kinematics.dh import DHJoint, KinematicTree, Link, dh_chain
from kinematics.skeletons import bat_skeleton, bat_wing
from kinematics.transforms import dh_modified, dh_standard, inverse, matrix_to_rpy, rpy_to_matrix


def planar_arm(l1=0.7, l2=0.4):
    return dh_chain([DHJoint("q1", a=l1), DHJoint("q2", a=l2)], name="planar")


def test_planar_two_link_arm_matches_the_textbook_formula():
    tree = planar_arm()
    q = torch.tensor([[0.3, -1.1], [2.0, 0.5], [0.0, 0.0]], dtype=torch.float64)
    tip = tree.point_positions(q, ["tip"])[:, 0]
    q1, q2 = q[:, 0], q[:, 1]
    expected = torch.stack([0.7 * torch.cos(q1) + 0.4 * torch.cos(q1 + q2),
                            0.7 * torch.sin(q1) + 0.4 * torch.sin(q1 + q2), torch.zeros_like(q1)], dim=-1)
    torch.testing.assert_close(tip, expected, rtol=0, atol=1e-14)
    # analytic Jacobian of the textbook arm
    _, jac = tree.point_jacobian(q, ["tip"])
    s1, s12 = torch.sin(q1), torch.sin(q1 + q2)
    c1, c12 = torch.cos(q1), torch.cos(q1 + q2)
    expected_jac = torch.stack([torch.stack([-0.7 * s1 - 0.4 * s12, -0.4 * s12], -1),
                                torch.stack([0.7 * c1 + 0.4 * c12, 0.4 * c12], -1)], dim=-2)
    torch.testing.assert_close(jac[:, 0, :2], expected_jac, rtol=0, atol=1e-14)


def test_standard_and_modified_rows_are_the_written_products():
    t, d, a, al = (torch.tensor(v, dtype=torch.float64) for v in (0.4, 0.2, -0.3, 1.1))

    def rz(x):
        return torch.tensor([[math.cos(x), -math.sin(x), 0, 0], [math.sin(x), math.cos(x), 0, 0], [0, 0, 1, 0],
                             [0, 0, 0, 1]], dtype=torch.float64)

    def rx(x):
        return torch.tensor([[1, 0, 0, 0], [0, math.cos(x), -math.sin(x), 0], [0, math.sin(x), math.cos(x), 0],
                             [0, 0, 0, 1]], dtype=torch.float64)

    def tz(x):
        m = torch.eye(4, dtype=torch.float64)
        m[2, 3] = x
        return m

    def tx(x):
        m = torch.eye(4, dtype=torch.float64)
        m[0, 3] = x
        return m

    torch.testing.assert_close(dh_standard(t, d, a, al), rz(0.4) @ tz(0.2) @ tx(-0.3) @ rx(1.1), rtol=0, atol=1e-15)
    torch.testing.assert_close(dh_modified(t, d, a, al), rx(1.1) @ tx(-0.3) @ rz(0.4) @ tz(0.2), rtol=0, atol=1e-15)


def test_prismatic_joint_moves_along_its_axis_and_limits_clamp():
    tree = dh_chain([DHJoint("slide", "prismatic", alpha=math.pi / 2, lower=0.0, upper=1.0), DHJoint("turn", a=0.5)])
    q = torch.tensor([[0.25, 0.0], [2.0, 0.0]], dtype=torch.float64)
    tip = tree.point_positions(tree.clamp(q), ["tip"])[:, 0]
    torch.testing.assert_close(tip, torch.tensor([[0.5, 0.0, 0.25], [0.5, 0.0, 1.0]], dtype=torch.float64))


@pytest.mark.parametrize("make", [lambda: bat_wing("R"), lambda: bat_skeleton()])
def test_point_jacobian_matches_autograd(make):
    tree = make()
    q = 0.4 * torch.randn(3, tree.n_joints, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    _, jac = tree.point_jacobian(q)
    auto = torch.autograd.functional.jacobian(lambda v: tree.point_positions(v).sum(0), q)  # (P, 3, N, J)
    torch.testing.assert_close(jac, auto.permute(2, 0, 1, 3), rtol=0, atol=1e-12)


def test_gradcheck_through_joints_and_link_parameters():
    tree = bat_wing("R")
    q = 0.3 * torch.randn(2, tree.n_joints, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    q.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: tree.point_positions(v), (q,))
    # link lengths, twists and marker offsets: through torch.func.functional_call on the module
    names = ("a", "alpha", "offsets")
    values = tuple(getattr(tree, n).detach().clone().requires_grad_(True) for n in names)

    def fn(*v):
        return torch.func.functional_call(tree, dict(zip(names, v)), (q.detach(),))

    assert torch.autograd.gradcheck(fn, values)


def test_parameter_jacobian_matches_autograd():
    tree = bat_wing("R")
    q = 0.3 * torch.randn(2, tree.n_joints, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    fr = tree.frame_index
    params = [("a", fr("elbow_R_flexion")), ("d", fr("shoulder_R_rotation")), ("alpha", fr("wrist_R_flexion")),
              ("theta", fr("cmc4_R_spread")), ("origin_x", fr("shoulder_R_flap")),
              ("offset_y", tree.point_index("tip5_R"))]
    _, jac = tree.parameter_jacobian(q, params)
    names = ["a", "d", "alpha", "theta", "origin_xyz", "offsets"]
    values = {n: getattr(tree, n).detach().clone() for n in names}
    auto = torch.func.jacrev(lambda v: torch.func.functional_call(tree, v, (q,)))(values)
    slots = {"origin_x": ("origin_xyz", 0), "offset_y": ("offsets", 1)}
    for k, (kind, index) in enumerate(params):
        name, col = slots.get(kind, (kind, None))
        expected = auto[name][..., index] if col is None else auto[name][..., index, col]
        torch.testing.assert_close(jac[..., k], expected, rtol=0, atol=1e-12, msg=f"{kind} {index}")


def test_whole_bat_tree_is_batched_without_a_loop_over_configurations():
    tree = bat_skeleton()
    assert tree.n_joints == 6 + 1 + 2 * 17 + 2 * 4
    q = torch.zeros(4, 3, tree.n_joints, dtype=torch.float64)
    assert tree.forward_kinematics(q).shape == (4, 3, tree.n_frames, 4, 4)
    assert tree.point_positions(q).shape == (4, 3, len(tree.point_names), 3)


def test_floating_base_rows_translate_and_rotate_as_named():
    tree = bat_skeleton(legs=(), tail=False)
    values = {j: 0.0 for j in tree.joint_names}
    values.update(body_x=1.0, body_y=2.0, body_z=3.0)
    pose = tree.forward_kinematics(tree.joint_vector(values), frames=["thorax"])[0]
    torch.testing.assert_close(pose[:3, 3], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    torch.testing.assert_close(pose[:3, :3], torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-14)
    values.update(body_yaw=0.5, body_pitch=-0.2, body_roll=0.3)
    pose = tree.forward_kinematics(tree.joint_vector(values), frames=["thorax"])[0]
    expected = rpy_to_matrix(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64))
    torch.testing.assert_close(pose[:3, :3], expected, rtol=0, atol=1e-14)


def test_rpy_round_trip_and_rigid_inverse():
    rpy = torch.tensor([[0.3, -0.4, 2.0], [-1.0, 1.2, -2.5]], dtype=torch.float64)
    torch.testing.assert_close(matrix_to_rpy(rpy_to_matrix(rpy)), rpy)
    pose = dh_standard(*(torch.tensor(v, dtype=torch.float64) for v in (0.3, 0.1, 0.2, -0.7)))
    torch.testing.assert_close(inverse(pose) @ pose, torch.eye(4, dtype=torch.float64), rtol=0, atol=1e-15)


def test_bad_trees_and_joint_vectors_are_named():
    with pytest.raises(ValueError, match="names parent 'ghost'"):
        KinematicTree([Link("a", parent="ghost")])
    with pytest.raises(ValueError, match="cycle"):
        KinematicTree([Link("a", parent="b"), Link("b", parent="a")])
    with pytest.raises(ValueError, match="two links are named"):
        KinematicTree([Link("a"), Link("a")])
    tree = planar_arm()
    with pytest.raises(ValueError, match="needs 2 values"):
        tree.point_positions(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="no point named 'nose'"):
        tree.point_positions(torch.zeros(2), ["nose"])
    with pytest.raises(ValueError, match="limits"):
        DHJoint("bad", lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match="type must be"):
        DHJoint("bad", "spherical")


def test_dtype_follows_the_joint_values():
    tree = bat_wing("R")
    q = torch.zeros(2, tree.n_joints, dtype=torch.float32)
    assert tree.point_positions(q).dtype == torch.float32
    assert tree.point_jacobian(q)[1].dtype == torch.float32
    torch.testing.assert_close(tree.point_positions(q), tree.point_positions(q.double()).float())


def _np_dh(theta, d, a, alpha):
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return torch.tensor([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d],
                         [0, 0, 0, 1]], dtype=torch.float64)


def test_branch_from_a_middle_frame_with_an_origin_matches_a_hand_composition():
    links = [
        Link("arm", [DHJoint("q1", a=1.0, alpha=0.3), DHJoint("q2", a=0.8)],
             points={"tip": (0.0, 0.0, 0.0), "mid": {"offset": (0.0, 0.2, 0.0), "frame": "q1"}}),
        Link("side", [DHJoint("q3", "revolute", d=0.1, a=0.3, alpha=-0.4), DHJoint("q4", "prismatic", alpha=0.2)],
             parent="arm", parent_frame="q1", origin_xyz=(0.0, 0.0, 0.5), origin_rpy=(0.1, -0.2, 0.3),
             points={"end": (0.05, 0.0, 0.0)}),
        Link("other", [DHJoint("q5", a=0.4)], parent="arm", points={"far": (0.0, 0.0, 0.1)}),
    ]
    tree = KinematicTree(links)
    q1, q2, q3, q4, q5 = 0.4, -0.7, 1.1, 0.25, 0.6
    q = torch.tensor([q1, q2, q3, q4, q5], dtype=torch.float64)
    f1 = _np_dh(q1, 0, 1.0, 0.3)
    f2 = f1 @ _np_dh(q2, 0, 0.8, 0)
    origin = torch.eye(4, dtype=torch.float64)
    origin[:3, :3] = rpy_to_matrix(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))
    origin[:3, 3] = torch.tensor([0.0, 0.0, 0.5])
    f3 = f1 @ origin @ _np_dh(q3, 0.1, 0.3, -0.4)
    f4 = f3 @ _np_dh(0.0, q4, 0.0, 0.2)
    f5 = f2 @ _np_dh(q5, 0, 0.4, 0)

    def apply(frame, offset):
        return (frame @ torch.tensor([*offset, 1.0], dtype=torch.float64))[:3]

    expected = {"tip": f2[:3, 3], "mid": apply(f1, (0.0, 0.2, 0.0)), "end": apply(f4, (0.05, 0.0, 0.0)),
                "far": apply(f5, (0.0, 0.0, 0.1))}
    got = tree.point_positions(q, list(expected))
    for i, name in enumerate(expected):
        torch.testing.assert_close(got[i], expected[name], rtol=0, atol=1e-14, msg=name)
    _, jac = tree.point_jacobian(q.unsqueeze(0))
    auto = torch.autograd.functional.jacobian(lambda v: tree.point_positions(v), q)
    torch.testing.assert_close(jac[0], auto, rtol=0, atol=1e-13)


def test_modified_rows_with_origins_jacobians_match_autograd():
    links = [
        Link("arm", [DHJoint("q1", a=0.2, alpha=0.3, convention="modified"),
                     DHJoint("q2", "prismatic", a=0.8, alpha=-0.5, convention="modified")],
             points={"tip": (0.1, 0.0, 0.0)}),
        Link("side", [DHJoint("q3", d=0.1, a=0.3, alpha=-0.4, convention="modified")], parent="arm",
             parent_frame="q1", origin_xyz=(0.0, 0.1, 0.5), origin_rpy=(0.1, -0.2, 0.3),
             points={"end": (0.05, 0.02, 0.0)}),
    ]
    tree = KinematicTree(links)
    q = torch.tensor([[0.4, 0.3, 1.1], [-0.2, -0.1, 0.5]], dtype=torch.float64)
    _, jac = tree.point_jacobian(q)
    auto = torch.autograd.functional.jacobian(lambda v: tree.point_positions(v).sum(0), q)
    torch.testing.assert_close(jac, auto.permute(2, 0, 1, 3), rtol=0, atol=1e-13)
    params = [(kind, tree.frame_index(f)) for f in ("q1", "q2", "q3") for kind in ("theta", "d", "a", "alpha")]
    params += [("origin_y", tree.frame_index("q3"))]
    _, pjac = tree.parameter_jacobian(q, params)
    names = ["theta", "d", "a", "alpha", "origin_xyz"]
    values = {n: getattr(tree, n).detach().clone() for n in names}
    auto = torch.func.jacrev(lambda v: torch.func.functional_call(tree, v, (q,)))(values)
    for k, (kind, index) in enumerate(params):
        expected = auto["origin_xyz"][..., index, 1] if kind == "origin_y" else auto[kind][..., index]
        torch.testing.assert_close(pjac[..., k], expected, rtol=0, atol=1e-13, msg=f"{kind} {index}")
