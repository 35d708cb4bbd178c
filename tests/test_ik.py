"""Properties of the analytic IK: exact round trips, uniqueness, limits, the URDF's agreement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app import ik
from app.assets import asset

LO, HI = ik.JOINT_LIMITS[:, 0], ik.JOINT_LIMITS[:, 1]


def test_round_trip_is_exact_and_unique_for_1e5_random_joints():
    q = ik.random_q(100_000, np.random.default_rng(0))
    result = ik.inverse(ik.forward(q))
    assert result.ok.all()
    np.testing.assert_allclose(result.q, q, rtol=0, atol=1e-9)


def test_round_trip_at_the_limits_is_accepted():
    rng = np.random.default_rng(1)
    q = ik.random_q(2000, rng)
    # Put one random joint of each sample exactly on a random one of its limits.
    joint = rng.integers(0, 6, size=len(q))
    side = rng.integers(0, 2, size=len(q))
    q[np.arange(len(q)), joint] = ik.JOINT_LIMITS[joint, side]
    result = ik.inverse(ik.forward(q))
    assert result.ok.all()
    np.testing.assert_allclose(result.q, q, rtol=0, atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(
    pos=st.tuples(*[st.floats(-0.3, 0.3) for _ in range(3)]),
    rotvec=st.tuples(*[st.floats(-3.1, 3.1) for _ in range(3)]),
)
def test_forward_of_inverse_reproduces_every_solvable_pose(pos, rotvec):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = pos
    q, ok = ik.inverse(T)
    if ok:
        np.testing.assert_allclose(ik.forward(q), T, atol=1e-9)


def test_forward_of_inverse_on_random_poses_and_ok_exactly_when_within_limits():
    rng = np.random.default_rng(2)
    n = 50_000
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=3).as_matrix()
    T[:, :3, 3] = rng.uniform(-0.25, 0.25, size=(n, 3))
    q, ok = ik.inverse(T)
    assert 0 < ok.sum() < n  # random poses: some solvable, most not
    np.testing.assert_allclose(ik.forward(q[ok]), T[ok], atol=1e-9)
    # Where there is an analytic answer at all, it reproduces the pose; ok is its limit check.
    has_answer = ~np.isnan(q).any(axis=-1)
    np.testing.assert_allclose(ik.forward(q[has_answer]), T[has_answer], atol=1e-9)
    np.testing.assert_array_equal(ok[has_answer], ik.within_limits(q[has_answer]))


@pytest.mark.parametrize("joint", range(6))
@pytest.mark.parametrize("side", [0, 1])
def test_poses_needing_a_joint_beyond_its_limit_are_rejected_and_named(joint, side):
    rng = np.random.default_rng(10 * joint + side)
    q = ik.random_q(500, rng)
    span = HI[joint] - LO[joint]
    beyond = rng.uniform(1e-6, 0.2, size=len(q)) * span
    q[:, joint] = HI[joint] + beyond if side else LO[joint] - beyond
    # Keep the configurations where the analytic solution is still this q (d3 > 0, |q5| < pi/2,
    # |q1|, |q2| < pi/2, angles not wrapped past pi), so the pose truly needs that joint.
    keep = (q[:, 2] > 0) & (np.abs(q[:, 4]) < np.pi / 2) & (np.abs(q[:, :2]) < np.pi / 2).all(1)
    keep &= (np.abs(q[:, [3, 5]]) < np.pi).all(1)
    q = q[keep]
    result = ik.inverse(ik.forward(q))
    assert not result.ok.any()
    np.testing.assert_allclose(result.q, q, atol=1e-9)
    for qi in result.q[:20]:
        named = ik.violated_joints(qi)
        assert len(named) == 1 and named[0].startswith(ik.JOINT_NAMES[joint])


def test_far_away_and_too_close_poses_are_rejected():
    rng = np.random.default_rng(4)
    T = ik.forward(ik.random_q(1000, rng))
    far = T.copy()
    far[:, :3, 3] *= (0.6 / np.linalg.norm(T[:, :3, 3], axis=-1))[:, None]  # past 0.23 m
    assert not ik.inverse(far).ok.any()
    # The wrist point closer to the RCM than the 0.01 m minimum insertion.
    q = ik.random_q(1000, rng)
    q[:, 2] = rng.uniform(1e-4, 0.0099, size=len(q))
    result = ik.inverse(ik.forward(q))
    assert not result.ok.any()
    assert all(ik.violated_joints(qi)[0].startswith("outer_insertion") for qi in result.q[:50])


def test_broadcasting_over_batch_shapes():
    q = ik.random_q(12, np.random.default_rng(5)).reshape(3, 4, 6)
    T = ik.forward(q)
    assert T.shape == (3, 4, 4, 4)
    result = ik.inverse(T)
    assert result.q.shape == (3, 4, 6) and result.ok.shape == (3, 4)
    single = ik.inverse(T[1, 2])
    assert single.q.shape == (6,) and single.ok.shape == ()
    np.testing.assert_allclose(single.q, q[1, 2], atol=1e-9)
    np.testing.assert_allclose(ik.forward(q[0]), T[0])
    assert ik.forward(q[0, 0]).shape == (4, 4)


@pytest.mark.parametrize(
    ("fn", "arg", "message"),
    [
        (ik.forward, np.zeros(5), r"shape \(\.\.\., 6\) but got \(5,\)"),
        (ik.forward, np.full(6, np.nan), "finite"),
        (ik.inverse, np.eye(3), r"shape \(\.\.\., 4, 4\) but got \(3, 3\)"),
        (ik.inverse, np.full((4, 4), np.inf), "finite"),
        (ik.violated_joints, np.zeros(7), r"shape \(6,\) but got \(7,\)"),
    ],
)
def test_bad_input_raises_a_clear_value_error(fn, arg, message):
    with pytest.raises(ValueError, match=message):
        fn(arg)


def test_limit_margin_is_one_mid_range_and_zero_at_limits():
    mid = ik.JOINT_LIMITS.mean(axis=1)
    np.testing.assert_allclose(ik.limit_margin(mid), 1.0)
    np.testing.assert_allclose(ik.limit_margin(LO), 0.0, atol=1e-12)
    np.testing.assert_allclose(ik.limit_margin(HI), 0.0, atol=1e-12)


def test_urdf_chain_matches_forward_kinematics():
    yourdfpy = pytest.importorskip("yourdfpy")
    urdf = yourdfpy.URDF.load(str(asset("urdf", "psm.urdf")), load_meshes=False)
    assert list(urdf.actuated_joint_names[:6]) == list(ik.JOINT_NAMES)
    assert all("jaw" in name for name in urdf.actuated_joint_names[6:])
    for q in ik.random_q(200, np.random.default_rng(6)):
        urdf.update_cfg(np.concatenate([q, np.zeros(len(urdf.actuated_joint_names) - 6)]))
        T = urdf.get_transform("tool_tip", "remote_center")
        np.testing.assert_allclose(T, ik.forward(q), atol=1e-9)


def test_urdf_limits_match_the_joint_limits():
    yourdfpy = pytest.importorskip("yourdfpy")
    urdf = yourdfpy.URDF.load(str(asset("urdf", "psm.urdf")), load_meshes=False)
    for name, (lo, hi) in zip(ik.JOINT_NAMES, ik.JOINT_LIMITS, strict=True):
        limit = urdf.joint_map[name].limit
        assert (limit.lower, limit.upper) == pytest.approx((lo, hi), abs=1e-12)


def test_pybullet_loads_the_urdf_and_agrees_with_forward_kinematics():
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(
            str(asset("urdf", "psm.urdf")),
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        joints = {
            p.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
            for j in range(p.getNumJoints(body, physicsClientId=client))
        }
        links = {
            p.getJointInfo(body, j, physicsClientId=client)[12].decode(): j
            for j in range(p.getNumJoints(body, physicsClientId=client))
        }
        q = ik.random_q(1, np.random.default_rng(7))[0]
        for name, value in zip(ik.JOINT_NAMES, q, strict=True):
            p.resetJointState(body, joints[name], value, physicsClientId=client)
        state = p.getLinkState(
            body, links["tool_tip"], computeForwardKinematics=True, physicsClientId=client
        )
        pos, quat = np.array(state[4]), np.array(state[5])
        T = ik.forward(q)
        np.testing.assert_allclose(pos, T[:3, 3], atol=1e-6)
        R = Rotation.from_quat(quat).as_matrix()
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)
    finally:
        p.disconnect(client)
