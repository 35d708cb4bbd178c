"""The HMI headless: the app runs in-process, synthetic viser events stand in for the browser.

Rays and boxes come from the endoscope camera at known pixels, so the expected tissue point is
the simulator's ground truth (its analytic surface), never the app's own output.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
import types

import numpy as np
import pytest
import viser
from viser import _messages

from app.server import create_app


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    log = tmp_path_factory.mktemp("log") / "session.jsonl"
    app = create_app(port=0, session_log=log)
    app.speed.value = 10.0
    yield app
    app.close()
    app.server.stop()


@pytest.fixture(autouse=True)
def fresh(app):
    app.reset()
    app.arm_choice.value = "auto"
    app.radius_mm.value = 12.0
    app.height_pct.value = 60.0
    app.auto_execute.value = True
    app.speed.value = 10.0
    app.show_nonviable.value = False
    app.n_yaw.value = 72
    app.messages.clear()
    yield


def click_at(app, u: float, v: float, client=None) -> None:
    d = app.camera.ray(u, v)
    app.handle_click(
        viser.SceneClickEvent(
            client=client, client_id=0, ray_origin=(0.0, 0.0, 0.0), ray_direction=tuple(d),
            screen_pos=(u / app.camera.width, v / app.camera.height), modifier=None,
        )
    )  # fmt: skip


def click_ray(app, origin, direction) -> None:
    app.handle_click(
        viser.SceneClickEvent(
            client=None, client_id=0, ray_origin=tuple(origin), ray_direction=tuple(direction),
            screen_pos=(0.5, 0.5), modifier=None,
        )
    )  # fmt: skip


def wait_map(app, timeout=10.0):
    assert app.worker.wait_idle(timeout)
    deadline = time.monotonic() + timeout
    while app.exit_map is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return app.exit_map


def log_events(app):
    lines = app.log.path.read_text().splitlines()
    return [json.loads(line) for line in lines]


@pytest.mark.parametrize(("u", "v"), [(319.5, 239.5), (250.0, 200.0), (400.0, 300.0)])
def test_click_picks_an_entry_on_the_true_tissue(app, u, v):
    click_at(app, u, v)
    truth = app.scene.tissue_point_from_pixel(u, v)
    assert np.linalg.norm(app.entry - truth) < 0.001
    true_normal = app.scene.tissue_normal(truth[0], truth[1])
    assert np.degrees(np.arccos(np.clip(app.normal @ true_normal, -1, 1))) < 10
    assert app.entry_marker.visible
    np.testing.assert_allclose(app.entry_marker.position, app.entry, atol=1e-7)


def test_box_select_picks_the_entry_at_its_centre(app):
    # A box of 24 x 24 pixels around pixel (330, 250), in the endoscope's view (no client camera).
    w, h = app.camera.width, app.camera.height
    ev = viser.SceneRectSelectEvent(
        client=None, client_id=0, screen_min=(318 / w, 238 / h), screen_max=(342 / w, 262 / h),
        modifier="shift",
    )  # fmt: skip
    app.handle_rect_select(ev)
    truth = app.scene.tissue_point_from_pixel(329.5, 249.5)
    assert np.linalg.norm(app.entry - truth) < 0.001


def test_box_select_projects_with_the_clients_camera(app):
    # A browser camera moved 10 mm to the right: the same box now selects tissue further right.
    camera = types.SimpleNamespace(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.010, 0.0, 0.0), fov=app.camera.vfov,
        aspect=app.camera.width / app.camera.height,
    )  # fmt: skip
    client = types.SimpleNamespace(camera=camera)
    ev = viser.SceneRectSelectEvent(
        client=client, client_id=0, screen_min=(0.48, 0.48), screen_max=(0.52, 0.52),
        modifier="shift",
    )  # fmt: skip
    app.handle_rect_select(ev)
    assert app.entry[0] == pytest.approx(0.010, abs=0.001)


def test_full_flow_entry_exit_drive_and_log(app):
    before = len(log_events(app))
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    assert exit_map is not None and exit_map.viable.any()
    shown = np.zeros(len(exit_map.yaw), dtype=bool)
    for arm in app.arms:
        node = app.server.scene.get_handle_by_name(f"/exits/markers_{arm}")
        assert node is not None and node.visible
        np.testing.assert_allclose(node.batched_positions, exit_map.exit_points, atol=1e-6)
        mine = np.asarray(node.batched_scales) > 1e-4
        np.testing.assert_array_equal(mine, np.array(exit_map.arm) == arm)  # each its best arm
        shown |= mine
    np.testing.assert_array_equal(shown, exit_map.viable)
    assert not app.server.scene.get_handle_by_name("/exits/markers_none").visible
    k = int(np.argmax(exit_map.score))
    # Click the marker through viser's own dispatch, as the browser would.
    send_node_click(app, f"/exits/markers_{exit_map.arm[k]}", k, exit_map.exit_points[k])
    assert app.drive_done.wait(60), app.status
    plan = app.plan
    assert plan is not None and plan.ok
    tip = plan.needle_tip
    assert np.min(np.linalg.norm(tip - app.entry, axis=-1)) < 1e-4
    assert np.min(np.linalg.norm(tip - exit_map.exit_points[k], axis=-1)) < 1e-4
    # The simulator followed: the needle is left where the drive ended it, and the gripper,
    # having let go, is back home.
    np.testing.assert_allclose(app.scene.needle_pose(), plan.Ts_cam_needle[-1], atol=1e-9)
    home = app.scene.home_q(plan.arm)
    np.testing.assert_allclose(app.scene.joint_positions(plan.arm), home, atol=1e-6)
    np.testing.assert_allclose(app.q[plan.arm], home, atol=1e-9)
    assert app.progress.value == pytest.approx(100.0)
    assert app.shown_sample == len(plan.t) - 1
    events = log_events(app)[before:]
    assert [e["event"] for e in events] == ["entry", "exit_map", "exit", "drive_done"]
    assert all(isinstance(e["t"], float) for e in events)
    assert np.allclose(events[0]["point"], app.entry)
    assert len(events[1]["exits"]) == len(exit_map.yaw) and "ms" in events[1]
    assert events[2]["arm"] == plan.arm and np.allclose(events[2]["point"], exit_map.exit_points[k])
    path = np.array(events[3]["needle_tip_path"])
    assert np.min(np.linalg.norm(path - exit_map.exit_points[k], axis=-1)) < 1e-4
    # After the drive, Re-render puts the needle into the stereo cloud: the part of the needle
    # above the tissue was not in the old cloud and is in the new one.
    from scipy.spatial import cKDTree

    T, r = app.scene.needle_pose(), plan.needle.radius
    phi = np.linspace(-np.pi, 0.0, 400)
    arc = (T @ np.stack([r * np.cos(phi), r * np.sin(phi), 0 * phi, 1 + 0 * phi]))[:3].T
    above = arc[(arc - exit_map.entry) @ exit_map.normal > 0.0005]
    assert len(above) > 50
    before = cKDTree(app._cloud_points).query(above)[0]
    app.rerender(background=False)
    after = cKDTree(app._cloud_points).query(above)[0]
    assert np.median(before) > 0.002
    assert (after < 0.0006).mean() > 0.25


def send_node_click(app, name: str, instance: int, target: np.ndarray) -> None:
    fake_id = 987654

    class FakeClient:
        client_id = fake_id

    app.server._connected_clients[fake_id] = FakeClient()
    try:
        d = target / np.linalg.norm(target)
        msg = _messages.SceneNodeClickMessage(
            name=name, instance_index=instance, ray_origin=(0.0, 0.0, 0.0),
            ray_direction=tuple(d), screen_pos=(0.5, 0.5), modifier=None,
        )  # fmt: skip
        asyncio.run_coroutine_threadsafe(
            app.server.scene._handle_node_click_updates(fake_id, msg), app.server.get_event_loop()
        ).result(5)
        deadline = time.monotonic() + 5
        while app.plan is None and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        app.server._connected_clients.pop(fake_id, None)


def test_click_on_the_cloud_snaps_to_the_nearest_viable_exit(app):
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    k = int(np.argmax(exit_map.score))
    # 2 mm from the best exit, toward the entry: off every marker, on the tissue.
    target = exit_map.exit_points[k] + 0.002 * (exit_map.entry - exit_map.exit_points[k]) / 0.0192
    click_ray(app, (0, 0, 0), target / np.linalg.norm(target))
    viable = np.flatnonzero(exit_map.viable)
    d = target / np.linalg.norm(target)
    pts = exit_map.exit_points[viable]
    ray_dist = np.linalg.norm(pts - (pts @ d)[:, None] * d, axis=-1)
    assert app.chosen == viable[np.argmin(ray_dist)]
    assert app.drive_done.wait(60)


def test_click_on_empty_space_is_refused_and_keeps_the_entry(app):
    click_at(app, 319.5, 239.5)
    entry = app.entry.copy()
    click_ray(app, (0, 0, 0), (0.0, -1.0, 0.0))
    assert any("Nothing under the pointer" in m for _, m in app.messages)
    np.testing.assert_array_equal(app.entry, entry)


def test_nan_from_the_client_is_refused(app):
    click_ray(app, (0, 0, 0), (float("nan"), 0.0, 1.0))
    click_ray(app, (0, 0, float("inf")), (0.0, 0.0, 1.0))
    app.handle_rect_select(
        viser.SceneRectSelectEvent(
            client=None, client_id=0, screen_min=(float("nan"), 0.1), screen_max=(0.2, 0.2),
            modifier="shift",
        )
    )  # fmt: skip
    assert sum("invalid" in m for _, m in app.messages) == 3
    assert app.entry is None


def test_box_with_too_few_points_is_refused(app):
    # A box one pixel wide at the image's left border, where the matcher has no disparity.
    ev = viser.SceneRectSelectEvent(
        client=None, client_id=0, screen_min=(0.0, 0.5), screen_max=(0.0008, 0.501),
        modifier="shift",
    )  # fmt: skip
    app.handle_rect_select(ev)
    assert any("at least" in m and "points" in m for _, m in app.messages)
    assert app.entry is None


def test_click_on_a_non_viable_exit_says_so(app):
    app.show_nonviable.value = True
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    k = int(np.flatnonzero(~exit_map.viable)[0])
    p = exit_map.exit_points[k]
    click_ray(app, (0, 0, 0), p / np.linalg.norm(p))
    assert any("not reachable" in m for _, m in app.messages)
    assert app.chosen is None and app.plan is None


def test_entry_without_a_viable_exit_suggests_what_to_change(app):
    app.arm_choice.value = "psm1"
    # Tissue tilted 30 degrees toward psm1's side: psm1 cannot drive there, psm2 can.
    app.set_entry(np.array([-0.025, 0.0, 0.08]), np.array([-0.5, 0.0, -np.sqrt(0.75)]))
    exit_map = wait_map(app)
    assert exit_map is not None and not exit_map.viable.any()
    text = " ".join(m for _, m in app.messages)
    assert "No viable exit" in text and "height" in text and "psm2" in text


def test_rapid_clicks_draw_only_the_latest_plan(app):
    pixels = [(200 + 10 * i, 180 + 6 * i) for i in range(20)]
    for u, v in pixels:
        click_at(app, u, v)
    exit_map = wait_map(app)
    np.testing.assert_array_equal(exit_map.entry, app.entry)
    node = app.server.scene.get_handle_by_name("/exits/markers_psm1")
    np.testing.assert_allclose(node.batched_positions, exit_map.exit_points, atol=1e-6)
    # The drawn map is the last entry's: its exits lie on the circle around that entry.
    d = np.linalg.norm(np.asarray(node.batched_positions) - app.entry, axis=-1)
    np.testing.assert_allclose(d, exit_map.needle.bite, atol=1e-6)


def test_show_non_viable_toggles_faint_markers(app):
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    node = app.server.scene.get_handle_by_name("/exits/markers_none")
    app.show_nonviable.value = True
    assert node.visible
    np.testing.assert_array_equal(np.asarray(node.batched_scales) > 1e-4, ~exit_map.viable)
    assert (np.asarray(node.batched_opacities) < 1).all()
    app.show_nonviable.value = False
    assert not node.visible


def test_new_entry_cancels_a_running_drive(app):
    app.speed.value = 0.25
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    app.select_exit(int(np.argmax(exit_map.score)))
    time.sleep(1.0)
    runner = app._runner
    assert runner is not None and runner.is_alive()
    before = [e["event"] for e in log_events(app)]
    click_at(app, 300, 220)
    assert not runner.is_alive()  # stopped, not left running in the background
    assert app.plan is None and app.chosen is None
    # The arm is where the interrupted drive left it, and the app knows it.
    arm = next(a for a in app.arms if not np.allclose(app.q[a], app.scene.home_q(a)))
    np.testing.assert_allclose(app.scene.joint_positions(arm), app.q[arm], atol=1e-6)
    wait_map(app)
    after = [e["event"] for e in log_events(app)]
    assert after[len(before) :] == ["entry", "exit_map"]
    # The next drive starts from there, and still reaches the entry above the tissue.
    exit_map = app.exit_map
    app.speed.value = 10.0
    k = int(np.argmax(exit_map.score))
    q_before = app.q[exit_map.arm[k]].copy()
    plan = app.select_exit(k)
    assert plan is not None, app.messages
    np.testing.assert_allclose(plan.q[0], q_before)
    assert app.drive_done.wait(60)


def test_a_second_exit_pick_is_refused_while_one_is_chosen(app):
    app.speed.value = 0.25
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    viable = np.flatnonzero(exit_map.viable)
    before = len(log_events(app))
    first = app.select_exit(int(viable[0]))
    assert first is not None
    assert app.select_exit(int(viable[-1])) is None
    assert any("already chosen" in m for _, m in app.messages)
    assert app.chosen == viable[0]
    assert [e["event"] for e in log_events(app)[before:]] == ["exit"]


def test_concurrent_execute_starts_one_drive(app):
    app.auto_execute.value = False
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    app.select_exit(int(np.argmax(exit_map.score)))
    before = len(log_events(app))
    threads = [threading.Thread(target=app.execute) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert app.drive_done.wait(60)
    time.sleep(0.3)
    assert [e["event"] for e in log_events(app)[before:]] == ["drive_done"]
    app.execute()  # a finished drive is not replayed
    assert any("That drive is done" in m for _, m in app.messages)


def test_pause_holds_the_drive_and_resume_finishes_it(app):
    click_at(app, 319.5, 239.5)
    exit_map = wait_map(app)
    app.select_exit(int(np.argmax(exit_map.score)))
    app.pause()
    time.sleep(0.3)
    held = app.shown_sample
    time.sleep(0.3)
    assert app.shown_sample == held and not app.drive_done.is_set()
    app.pause()
    assert app.drive_done.wait(60)


def test_needle_settings_replan_the_map(app):
    click_at(app, 319.5, 239.5)
    first = wait_map(app)
    app.radius_mm.value = 8.0
    time.sleep(0.05)
    second = wait_map(app)
    assert second is not first
    assert second.needle.radius == pytest.approx(0.008)
    d = np.linalg.norm(second.exit_points - second.entry, axis=-1)
    np.testing.assert_allclose(d, second.needle.bite, atol=1e-12)
