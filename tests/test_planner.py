"""Invariants of the needle drive, the exit map's geometry and viability, and the worker."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app import ik
from app.planner import (
    NeedleSpec,
    PlannerWorker,
    best_grasp,
    plan_drive,
    plan_exit_map,
    plan_exit_points,
)
from app.portals import DEFAULT_PORTALS, TASK_SITE

ENTRY = TASK_SITE
NORMAL = np.array([0.0, 0.0, -1.0])
PSM1 = DEFAULT_PORTALS["psm1"]


def _inv(T):
    return np.linalg.inv(T)


@pytest.fixture(scope="module")
def exit_map():
    return plan_exit_map(ENTRY, NORMAL, DEFAULT_PORTALS)


def test_exits_lie_in_the_tissue_plane_on_the_bite_circle(exit_map):
    needle = NeedleSpec()
    d = exit_map.exit_points - ENTRY
    np.testing.assert_allclose(d @ NORMAL, 0.0, atol=1e-12)
    expected = 2 * np.sqrt(needle.radius**2 - needle.height**2)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), expected, atol=1e-12)


def test_default_map_is_informative_and_scores_are_in_range(exit_map):
    assert 0 < exit_map.viable.sum() < len(exit_map.viable)
    assert ((exit_map.score >= 0) & (exit_map.score <= 1)).all()
    assert (exit_map.score[~exit_map.viable] == 0).all()
    for a, v in zip(exit_map.arm, exit_map.viable, strict=True):
        assert (a is None) == (not v)
    # Each arm contributes, and the best arm is the one with the higher score.
    counts = exit_map.counts()
    assert all(n > 0 for n in counts.values()), counts
    for k in np.flatnonzero(exit_map.viable):
        v, s = exit_map.per_arm[exit_map.arm[k]]
        assert v[k] and s[k] == exit_map.score[k]


def test_viability_agrees_with_pose_by_pose_checks(exit_map):
    # Recompute a few drives with plan_drive (a different code path) and compare verdicts.
    for k in range(0, len(exit_map.yaw), 6):
        for name, T in DEFAULT_PORTALS.items():
            plan = plan_drive(ENTRY, exit_map.exit_points[k], NORMAL, T, arm=name, n_arc=100)
            assert plan.ok == bool(exit_map.per_arm[name][0][k]), (k, name, plan.reason)


def _viable_drive(exit_map, **kw):
    k = int(np.argmax(exit_map.score))
    name = exit_map.arm[k]
    plan = plan_drive(ENTRY, exit_map.exit_points[k], NORMAL, DEFAULT_PORTALS[name], arm=name, **kw)
    assert plan.ok, plan.reason
    return plan, DEFAULT_PORTALS[name]


def test_drive_invariants(exit_map):
    plan, T_cam_rcm = _viable_drive(exit_map)
    needle = plan.needle
    # The needle is rigid in the gripper: the tip's coordinates in the tip frame are constant.
    tip_in_tip = np.einsum("nij,nj->ni", _inv(plan.Ts_cam_tip), np.c_[plan.needle_tip, np.ones(len(plan.t))])[:, :3]  # fmt: skip
    np.testing.assert_allclose(tip_in_tip - tip_in_tip[0], 0.0, atol=1e-9)
    # The centre and axis are constant.
    np.testing.assert_allclose(
        plan.Ts_cam_needle[:, :3, 3] - plan.Ts_cam_needle[0, :3, 3], 0, atol=1e-12
    )
    np.testing.assert_allclose(
        plan.Ts_cam_needle[:, :3, 2] - plan.Ts_cam_needle[0, :3, 2], 0, atol=1e-12
    )
    # The tip passes through entry and exit.
    assert np.linalg.norm(plan.needle_tip[plan.i_entry] - ENTRY) < 1e-6
    assert np.linalg.norm(plan.needle_tip[plan.i_exit] - plan.exit_point) < 1e-6
    # The needle tip stays on its circle and the gripper reaches the planned poses.
    r = np.linalg.norm(plan.needle_tip - plan.Ts_cam_needle[:, :3, 3], axis=-1)
    np.testing.assert_allclose(r, needle.radius, atol=1e-12)
    np.testing.assert_allclose(T_cam_rcm @ ik.forward(plan.q), plan.Ts_cam_tip, atol=1e-9)
    # q is within limits and continuous, and time increases within the speed limits.
    assert ik.within_limits(plan.q).all()
    dq = np.abs(np.diff(plan.q, axis=0))
    assert dq.max() < 0.1
    dt = np.diff(plan.t)
    assert (dt > 0).all()
    assert (dq / dt[:, None] <= ik.JOINT_SPEED_LIMITS * (1 + 1e-9)).all()


def test_approach_joins_the_current_pose_to_the_drive_above_the_tissue(exit_map):
    from app.planner import confirm_exits

    q0 = np.array([0.0, 0.0, 0.081, 0.0, 0.0, 0.0])  # the scene's home: shaft aimed at the site
    confirmed, plans = confirm_exits(exit_map, DEFAULT_PORTALS, dict.fromkeys(DEFAULT_PORTALS, q0))
    # Confirming only removes exits, and every exit left has its whole motion planned.
    assert not (confirmed.viable & ~exit_map.viable).any()
    assert confirmed.viable.sum() >= 0.9 * exit_map.viable.sum()
    assert sorted(plans) == list(np.flatnonzero(confirmed.viable))
    for k, plan in plans.items():
        assert plan.ok and plan.arm == confirmed.arm[k]
        np.testing.assert_allclose(plan.q[0], q0)
        assert plan.phase[0] == 0 and plan.phase[-1] == 1
        assert plan.phase[plan.i_entry] == 1 and (plan.phase[: plan.i_entry] == 0).all()
        assert ik.within_limits(plan.q).all()
        dt = np.diff(plan.t)
        assert (dt > 0).all()
        speed = np.abs(np.diff(plan.q, axis=0)) / dt[:, None]
        assert (speed <= ik.JOINT_SPEED_LIMITS * (1 + 1e-6)).all()
        # Before the entry, the needle tip and the jaws stay on the camera side of the tissue.
        before = slice(0, plan.i_entry)
        assert ((plan.needle_tip[before] - ENTRY) @ NORMAL > 0).all()
        tips = plan.Ts_cam_tip[before, :3, 3]
        pivots = tips - ik.A6 * plan.Ts_cam_tip[before, :3, 2]
        assert ((tips - ENTRY) @ NORMAL > 0).all() and ((pivots - ENTRY) @ NORMAL > 0).all()
        # The needle tip moves at most 15 mm/s on the way and 4 mm/s once near the tissue.
        tip_speed = np.linalg.norm(np.diff(plan.needle_tip, axis=0), axis=-1) / dt
        assert tip_speed.max() <= 0.015 * (1 + 1e-6)
        assert tip_speed[plan.i_entry :].max() <= 0.004 * (1 + 1e-6)
        assert np.linalg.norm(plan.needle_tip[plan.i_entry] - ENTRY) < 1e-6


def test_retreat_lifts_off_and_goes_home(exit_map):
    from app.planner import plan_retreat

    plan, T = _viable_drive(exit_map)
    home = np.array([0.0, 0.0, 0.081, 0.0, 0.0, 0.0])
    r = plan_retreat(plan.q[-1], home, NORMAL, T)
    assert r.ok
    np.testing.assert_allclose(r.q[0], plan.q[-1])
    np.testing.assert_allclose(r.q[-1], home)
    assert (np.diff(r.t) > 0).all() and ik.within_limits(r.q).all()
    tips = (T @ ik.forward(r.q[:12]))[:, :3, 3]
    assert (np.diff((tips - ENTRY) @ NORMAL) > 0).all()  # first straight up


def test_infeasible_drive_says_which_joint_and_where(exit_map):
    k = int(np.flatnonzero(~exit_map.per_arm["psm1"][0])[0])
    plan = plan_drive(ENTRY, exit_map.exit_points[k], NORMAL, PSM1, arm="psm1")
    assert not plan.ok
    assert plan.reason.startswith("psm1: ")
    assert "deg of the" in plan.reason
    assert len(plan.t) == 0 and plan.q.shape == (0, 6)
    # A far-away portal cannot reach at all: the insertion is named.
    far = PSM1.copy()
    far[:3, 3] = ENTRY + 0.5 * (PSM1[:3, 3] - ENTRY) / np.linalg.norm(PSM1[:3, 3] - ENTRY)
    plan = plan_drive(ENTRY, exit_map.exit_points[k], NORMAL, far, arm="psm1")
    assert not plan.ok and "outer_insertion" in plan.reason


def test_exit_off_the_circle_is_refused_with_the_distance():
    plan = plan_drive(ENTRY, ENTRY + [0.005, 0, 0], NORMAL, PSM1)
    assert not plan.ok and "mm from the entry" in plan.reason


def test_exit_slightly_off_the_circle_records_the_point_reached(exit_map):
    k = int(np.argmax(exit_map.score))
    arm = exit_map.arm[k]
    off = exit_map.exit_points[k] + [0.0002, 0.0, 0.0]
    plan = plan_drive(ENTRY, off, NORMAL, DEFAULT_PORTALS[arm])
    assert plan.ok, plan.reason
    assert np.linalg.norm(plan.needle_tip[plan.i_exit] - plan.exit_point) < 1e-9
    assert abs(np.linalg.norm(plan.exit_point - ENTRY) - plan.needle.bite) < 1e-12


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("radius", 0.0, "radius"),
        ("radius", -0.01, "radius"),
        ("radius", 12.0, "radius"),  # millimetres by mistake
        ("radius", float("nan"), "finite"),
        ("height_fraction", 0.0, r"\(0, 1\)"),
        ("height_fraction", 1.0, r"\(0, 1\)"),
        ("emergence", -1.0, "emergence"),
        ("grasp_depth", 0.05, "within the jaws"),
    ],
)
def test_needle_spec_validates(field, value, message):
    with pytest.raises(ValueError, match=message):
        replace(NeedleSpec(), **{field: value})


@pytest.mark.parametrize(
    ("entry", "normal", "message"),
    [
        ([0, 0, np.nan], [0, 0, -1], "entry should be finite"),
        ([0, 0], [0, 0, -1], r"shape \(3,\)"),
        ([0, 0, 0.08], [0, 0, 0], "non-zero"),
    ],
)
def test_bad_entry_raises_value_error(entry, normal, message):
    with pytest.raises(ValueError, match=message):
        plan_exit_points(entry, normal, PSM1)


def test_dense_arc_has_at_least_90_samples_including_the_exit():
    from app.planner import drive_angles

    needle = NeedleSpec()
    thetas = drive_angles(needle, 100)
    assert len(thetas) >= 90
    assert thetas[0] == 0 and needle.theta_exit in thetas and thetas[-1] == needle.theta_end


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dx=st.floats(-0.01, 0.01),
    dy=st.floats(-0.008, 0.008),
    tilt_x=st.floats(-0.3, 0.3),
    tilt_y=st.floats(-0.3, 0.3),
    radius=st.floats(0.006, 0.02),
    height=st.floats(0.3, 0.8),
)
def test_every_viable_exit_gives_a_valid_drive(dx, dy, tilt_x, tilt_y, radius, height):
    entry = TASK_SITE + [dx, dy, 0.0]
    normal = np.array([np.sin(tilt_x), np.sin(tilt_y), -1.0])
    normal /= np.linalg.norm(normal)
    needle = replace(NeedleSpec(), radius=radius, height_fraction=height)
    m = plan_exit_map(entry, normal, DEFAULT_PORTALS, needle, n_yaw=24)
    d = m.exit_points - entry
    np.testing.assert_allclose(d @ normal, 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), needle.bite, atol=1e-12)
    for k in np.flatnonzero(m.viable)[:3]:
        plan = plan_drive(
            entry, m.exit_points[k], normal, DEFAULT_PORTALS[m.arm[k]], needle, n_arc=100
        )
        assert plan.ok, plan.reason
        assert np.linalg.norm(plan.needle_tip[plan.i_exit] - m.exit_points[k]) < 1e-6
        assert ik.within_limits(plan.q).all()
        # Jaws stay on the camera side of the tissue plane.
        assert ((plan.Ts_cam_tip[:, :3, 3] - entry) @ normal > 0).all()


def test_best_grasp_finds_at_least_as_many_exits_as_the_default():
    needle, m = best_grasp(ENTRY, NORMAL, {"psm1": PSM1}, n_yaw=24, n_arc=30)
    default = plan_exit_map(ENTRY, NORMAL, {"psm1": PSM1}, NeedleSpec(), n_yaw=24, n_arc=30)
    assert m.viable.sum() >= default.viable.sum()
    again = plan_exit_map(ENTRY, NORMAL, {"psm1": PSM1}, needle, n_yaw=24, n_arc=30)
    np.testing.assert_array_equal(again.viable, m.viable)  # the map it reports is that grasp's


# ------------------------------------------------------------------------------------------
# The worker


def test_worker_latest_request_wins_under_a_burst():
    delivered = []
    done = threading.Event()

    def plan(request):
        time.sleep(0.002)
        return request * 10

    def on_result(request, result):
        delivered.append((request, result))
        if request == 99:
            done.set()

    worker = PlannerWorker(plan, on_result)
    try:
        for i in range(100):
            worker.submit(i)
        assert done.wait(5)
        assert worker.wait_idle(5)
        assert delivered[-1] == (99, 990)
        # Only results whose request was still the latest when they finished arrive.
        requests = [r for r, _ in delivered]
        assert requests == sorted(requests) and len(requests) < 100
    finally:
        worker.close()


def test_worker_drops_stale_results():
    delivered = []
    gate = threading.Event()

    def plan(request):
        if request == "slow":
            gate.wait(5)
        return request

    worker = PlannerWorker(plan, lambda req, res: delivered.append(res))
    try:
        worker.submit("slow")
        time.sleep(0.05)
        worker.submit("fast")
        gate.set()
        assert worker.wait_idle(5)
        assert delivered == ["fast"]
    finally:
        worker.close()


def test_worker_reports_exceptions_and_keeps_running():
    errors, results = [], []

    def plan(request):
        if request == "bad":
            raise ValueError("needle radius should be > 0 m but got 0")
        return request

    worker = PlannerWorker(plan, lambda q, r: results.append(r), lambda q, e: errors.append(e))
    try:
        worker.submit("bad")
        assert worker.wait_idle(5)
        worker.submit("good")
        assert worker.wait_idle(5)
        assert len(errors) == 1 and "radius" in str(errors[0])
        assert results == ["good"]
    finally:
        worker.close()
    with pytest.raises(RuntimeError, match="closed"):
        worker.submit("late")


def test_worker_submit_does_not_block_while_planning():
    started, gate, finished = threading.Event(), threading.Event(), threading.Event()

    def plan(request):
        started.set()
        gate.wait(10)
        finished.set()

    worker = PlannerWorker(plan, lambda q, r: None)
    try:
        worker.submit(1)
        assert started.wait(5)
        for i in range(50):
            worker.submit(i)  # would hang here if submit waited for the running plan
        assert not finished.is_set() and worker.busy
        gate.set()
        assert worker.wait_idle(5)
    finally:
        worker.close()
