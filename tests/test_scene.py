"""Tests of app/scene.py (and the texture it loads): camera model, stereo cloud, arms, needle."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from app import ik
from app.assets import asset
from app.meshes import needle_mesh
from app.planner import NeedleSpec
from app.portals import DEFAULT_PORTALS
from app.scene import StereoCamera, StereoCloud, StereoFrame, SurgicalScene
from app.texture import make_texture

F_EXPECTED = 320.0 / math.tan(0.35)


@pytest.fixture(scope="module")
def scene():
    with SurgicalScene() as s:
        yield s


@pytest.fixture(scope="module")
def frame(scene):
    """The default scene as first rendered (later tests may move the arms)."""
    return scene.render_stereo()


@pytest.fixture(scope="module")
def cloud(scene, frame):
    return scene.point_cloud_with_pixels(render=frame)


def _home(scene):
    for arm in scene.arms:
        scene.set_joint_positions(arm, scene.home_q(arm))
    scene.attach_needle("psm1")


# -- camera -----------------------------------------------------------------------------------


def test_camera_intrinsics():
    cam = StereoCamera()
    assert (cam.width, cam.height, cam.hfov, cam.baseline) == (640, 480, 0.70, 0.0058)
    K = cam.K
    assert K.shape == (3, 3)
    assert K[0, 0] == pytest.approx(F_EXPECTED, rel=1e-12)
    assert K[1, 1] == pytest.approx(F_EXPECTED, rel=1e-12)
    assert (K[0, 2], K[1, 2]) == (320.0, 240.0)
    assert 2 * math.atan(cam.cx / cam.fx) == pytest.approx(0.70, abs=1e-12)
    assert cam.vfov == pytest.approx(2 * math.atan(240.0 / F_EXPECTED), abs=1e-12)
    assert cam.vfov < cam.hfov
    # The right sensor shift puts zero disparity at the convergence distance.
    assert cam.disparity_from_depth(cam.convergence) == pytest.approx(0.0, abs=1e-9)
    assert cam.K_right[0, 2] == pytest.approx(320.0 + F_EXPECTED * 0.0058 / 0.080)
    assert cam.depth_from_disparity(cam.disparity_from_depth(0.0731)) == pytest.approx(0.0731)


def test_project_and_ray_round_trip():
    cam = StereoCamera()
    point = np.array([0.010, -0.005, 0.080])
    uv = cam.project(point)
    assert uv == pytest.approx([320 + F_EXPECTED * 0.125, 240 - F_EXPECTED * 0.0625], abs=1e-9)
    rng = np.random.default_rng(1)
    u, v = rng.uniform(0, 640, 500), rng.uniform(0, 480, 500)
    rays = cam.ray(u, v)
    assert np.linalg.norm(rays, axis=-1) == pytest.approx(np.ones(500))
    pts = rays * rng.uniform(0.02, 0.2, (500, 1))
    np.testing.assert_allclose(cam.project(pts), np.stack([u, v], -1), atol=1e-9)
    assert np.all(np.isnan(cam.project(np.array([0.0, 0.0, -0.1]))))


def test_zbuffer_agrees_with_the_camera_model(scene, frame):
    """The rendered depth at pixel (u, v) is the true tissue depth along ``camera.ray(u, v)``.

    Regressing the residual on the depth's pixel gradient measures any sub-pixel offset
    between the renderer and the model: a half-pixel or one-row convention error shows up.
    """
    vv, uu = np.mgrid[8:472:3, 8:632:3]
    keep = frame.tissue_mask[vv, uu]
    # Stay clear of the robot, whose silhouette edges are not tissue depth.
    robot = cv2.dilate((~frame.tissue_mask).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    keep &= ~robot[vv, uu]
    u, v = uu[keep].astype(float), vv[keep].astype(float)
    z = scene.tissue_point_from_pixel(u, v)[:, 2]
    zu = (
        scene.tissue_point_from_pixel(u + 0.5, v)[:, 2]
        - scene.tissue_point_from_pixel(u - 0.5, v)[:, 2]
    )
    zv = (
        scene.tissue_point_from_pixel(u, v + 0.5)[:, 2]
        - scene.tissue_point_from_pixel(u, v - 0.5)[:, 2]
    )
    resid = frame.depth[vv[keep], uu[keep]] - z
    assert np.median(np.abs(resid)) < 2e-5  # the mesh's facets: well under 0.02 mm
    A = np.stack([zu, zv, np.ones_like(zu)], -1)
    (du, dv, c), *_ = np.linalg.lstsq(A, resid, rcond=None)
    assert abs(du) < 0.1 and abs(dv) < 0.1, (du, dv)
    assert abs(c) < 1e-5


# -- tissue -----------------------------------------------------------------------------------


def test_tissue_is_curved_and_covers_the_view(scene, frame):
    cam, t = scene.camera, scene.tissue
    assert scene.tissue_height(0.0, 0.0) == pytest.approx(0.080, abs=1e-12)
    xs, ys = np.meshgrid(np.linspace(-0.03, 0.03, 121), np.linspace(-0.023, 0.023, 93))
    n = scene.tissue_normal(xs, ys)
    assert np.linalg.norm(n, axis=-1) == pytest.approx(np.ones(xs.shape))
    assert np.all(n[..., 2] < 0)
    slope = np.degrees(np.arccos(-n[..., 2]))
    assert 8.0 < slope.max() < 20.0, slope.max()  # not a plane, and gently sloped
    # The normal is the gradient's: compare with central differences of the height.
    h = 1e-6
    gx = (scene.tissue_height(xs + h, ys) - scene.tissue_height(xs - h, ys)) / (2 * h)
    gy = (scene.tissue_height(xs, ys + h) - scene.tissue_height(xs, ys - h)) / (2 * h)
    n_fd = np.stack([gx, gy, -np.ones_like(gx)], -1)
    n_fd /= np.linalg.norm(n_fd, axis=-1, keepdims=True)
    np.testing.assert_allclose(n, n_fd, atol=1e-6)
    # Both eyes' corner rays land on the patch with margin, and the left image has no background.
    corners = np.array([[0, 0], [639, 0], [0, 479], [639, 479]], float)
    for origin, K in ((np.zeros(3), cam.K), (np.array([cam.baseline, 0, 0]), cam.K_right)):
        d = np.stack([(corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1]], -1)
        d = np.concatenate([d, np.ones((4, 1))], -1)
        hit = t.intersect(origin, d / np.linalg.norm(d, axis=-1, keepdims=True))
        assert np.all(np.isfinite(hit))
        assert np.all(np.abs(hit[:, 0]) < t.half_width - 0.005)
        assert np.all(np.abs(hit[:, 1]) < t.half_height - 0.005)
    assert np.all(frame.labels >= 0)
    assert np.all(np.isfinite(frame.depth))


def test_texture_asset_is_the_generated_one():
    path = asset("textures", "tissue.png")
    assert path.stat().st_size < 3_000_000
    png = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    generated = make_texture()
    assert png.shape == generated.shape == (2048, 2048, 3)
    diff = np.abs(png.astype(int) - generated.astype(int))
    assert diff.mean() < 0.05 and diff.max() <= 2  # same recipe, same seed
    rgb = png.reshape(-1, 3).astype(int)
    green = (rgb[:, 1] - np.maximum(rgb[:, 0], rgb[:, 2])) > 100
    assert 0.001 < green.mean() < 0.05  # fiducials: present, and small
    tissue = rgb[~green].mean(axis=0)
    assert tissue[0] > tissue[1] + 40 and tissue[0] > tissue[2] + 40  # pinkish red


# -- stereo -----------------------------------------------------------------------------------


def test_frame_shapes(frame):
    assert frame.left.shape == frame.right.shape == (480, 640, 3)
    assert frame.left.dtype == frame.right.dtype == np.uint8
    assert frame.depth.shape == (480, 640)
    assert not np.array_equal(frame.left, frame.right)


def test_fiducial_disparity_matches_depth(scene, frame):
    """Green fiducials move between the eyes by ``f B / z`` minus the rig's sensor shift."""
    cam = scene.camera

    def blobs(img):
        rgb = img.astype(int)
        g = rgb[..., 1] - np.maximum(rgb[..., 0], rgb[..., 2])
        mask = (g > 60).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(mask)
        out = []
        for i in range(1, n):
            x, y, w, h, area = stats[i]
            if area < 15 or x < 3 or y < 3 or x + w > 637 or y + h > 477:
                continue
            vv, uu = np.nonzero(lab == i)
            wgt = g[vv, uu].astype(float)
            out.append((np.average(uu, weights=wgt), np.average(vv, weights=wgt), area, lab == i))
        return out

    left, right = blobs(frame.left), blobs(frame.right)
    near_robot = cv2.dilate((~frame.tissue_mask).astype(np.uint8), np.ones((41, 41), np.uint8))
    errors = []
    for ul, vl, area, m in left:
        if near_robot[m].any():
            continue
        z = scene.tissue_point_from_pixel(ul, vl)[2]
        expected = cam.fx * cam.baseline / z  # what a parallel rig would see
        for ur, vr, area_r, _ in right:
            d = ul - ur
            if abs(d + cam.disparity_offset - expected) < 3 and abs(vl - vr) < 2:
                assert abs(area_r - area) < 0.3 * area
                assert abs(vl - vr) < 0.5
                errors.append(d + cam.disparity_offset - expected)
    assert len(errors) >= 10, len(errors)
    assert np.max(np.abs(errors)) < 0.5, errors


def _depth_errors(frame, cloud):
    u, v = cloud.pixels[:, 0], cloud.pixels[:, 1]
    return np.abs(cloud.points[:, 2] - frame.depth[v, u])


def test_cloud_accuracy_and_coverage(scene, frame, cloud):
    assert cloud.points.shape[1] == 3 and cloud.points.dtype == np.float64
    assert cloud.colors.dtype == np.uint8
    u, v = cloud.pixels[:, 0], cloud.pixels[:, 1]
    np.testing.assert_array_equal(cloud.colors, frame.left[v, u])
    # Every point lies on its own pixel's ray.
    np.testing.assert_allclose(scene.camera.project(cloud.points), cloud.pixels, atol=1e-6)
    err = _depth_errors(frame, cloud)
    assert np.median(err) <= 0.25e-3
    assert np.percentile(err, 90) <= 0.5e-3
    on_tissue = np.zeros(frame.tissue_mask.shape, bool)
    on_tissue[v, u] = True
    coverage = (on_tissue & frame.tissue_mask).sum() / frame.tissue_mask.sum()
    assert coverage >= 0.90, coverage
    # The constant disparity error measured on the calibration target is tiny.
    assert abs(scene.disparity_bias) < 0.05


def test_cloud_comes_from_the_images_not_the_zbuffer(scene, frame, cloud):
    assert np.median(_depth_errors(frame, cloud)) > 1e-6  # not a copy of the z-buffer
    # Identical eyes mean zero disparity everywhere: the convergence depth, whatever the scene.
    fake = StereoFrame(
        left=frame.left,
        right=frame.left,
        depth=frame.depth,
        labels=frame.labels,
        tissue_mask=frame.tissue_mask,
        version=-1,
    )
    points, _ = scene.point_cloud(render=fake)
    assert len(points) > 0.5 * 640 * 480
    assert np.median(points[:, 2]) == pytest.approx(scene.camera.convergence, abs=2e-5)


def test_picked_point_lies_on_the_surface(scene, frame):
    """Pick as the UI does: the cloud point nearest to the clicked pixel's ray."""
    shown = scene.point_cloud_with_pixels(step=2, render=frame)
    robot = cv2.dilate((~frame.tissue_mask).astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
    rng = np.random.default_rng(7)
    picks = 0
    while picks < 40:
        u, v = rng.uniform(20, 620), rng.uniform(20, 460)
        if robot[int(v), int(u)]:
            continue
        ray = scene.camera.ray(u, v)
        along = shown.points @ ray
        perp = np.linalg.norm(shown.points - along[:, None] * ray, axis=1)
        pt = shown.points[np.argmin(perp)]
        h = scene.tissue_height(pt[0], pt[1])
        n = scene.tissue_normal(pt[0], pt[1])
        assert abs((pt[2] - h) * n[2]) <= 0.5e-3  # distance to the surface, to first order
        truth = scene.tissue_point_from_pixel(u, v)
        assert np.linalg.norm(pt - truth) <= 1e-3
        picks += 1


def test_point_cloud_cache_and_decimation(scene):
    _home(scene)
    p1, c1 = scene.point_cloud()
    frame = scene.last_frame
    p2, _ = scene.point_cloud()
    assert p2 is p1 and scene.last_frame is frame  # nothing changed: no new render or match
    assert c1.shape == p1.shape
    sparse = scene.point_cloud_with_pixels(step=4)
    assert isinstance(sparse, StereoCloud)
    assert np.all(sparse.pixels % 4 == 0)
    assert len(sparse.points) == pytest.approx(len(p1) / 16, rel=0.1)
    scene.set_joint_positions("psm2", scene.home_q("psm2"))
    p3, _ = scene.point_cloud()
    assert scene.last_frame is not frame and scene.last_frame.version > frame.version
    assert p3 is not p1
    with pytest.raises(ValueError, match="step"):
        scene.point_cloud(step=0)


# -- arms and needle --------------------------------------------------------------------------


def test_arms_load_at_the_portals_and_move(scene):
    assert set(scene.arms) == set(DEFAULT_PORTALS) == {"psm1", "psm2"}
    rng = np.random.default_rng(3)
    try:
        for arm, T_cam_rcm in scene.arms.items():
            np.testing.assert_array_equal(T_cam_rcm, DEFAULT_PORTALS[arm])
            for q in ik.random_q(25, rng):
                jaw = float(rng.uniform(0, 1.2))
                scene.set_joint_positions(arm, q, jaw=jaw)
                np.testing.assert_allclose(scene.joint_positions(arm), q, atol=1e-12)
                assert scene.jaw_angle(arm) == pytest.approx(jaw, abs=1e-12)
                np.testing.assert_allclose(
                    scene.arm_pose(arm), T_cam_rcm @ ik.forward(q), atol=1e-6, rtol=0
                )
    finally:
        _home(scene)


def test_bad_arm_input_is_refused(scene):
    q = scene.home_q("psm1")
    with pytest.raises(ValueError, match="psm3"):
        scene.set_joint_positions("psm3", q)
    with pytest.raises(ValueError, match="outer_insertion"):
        scene.set_joint_positions("psm1", q + np.array([0, 0, 1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"\(6,\)"):
        scene.set_joint_positions("psm1", q[:5])
    with pytest.raises(ValueError, match="jaw"):
        scene.set_joint_positions("psm1", q, jaw=3.0)


def test_needle_follows_the_gripper(scene):
    spec = NeedleSpec()
    rng = np.random.default_rng(5)
    try:
        for q in ik.random_q(10, rng):
            scene.set_joint_positions("psm1", q)
            expected = scene.arm_pose("psm1") @ spec.T_tip_needle
            np.testing.assert_allclose(scene.needle_pose(), expected, atol=1e-12)
            np.testing.assert_allclose(
                scene.needle_pose(),
                DEFAULT_PORTALS["psm1"] @ ik.forward(q) @ spec.T_tip_needle,
                atol=1e-6,
            )
        held = scene.needle_pose()
        scene.set_joint_positions("psm2", scene.home_q("psm2"))
        np.testing.assert_array_equal(scene.needle_pose(), held)  # psm2 does not carry it
        elsewhere = np.eye(4)
        elsewhere[:3, 3] = [0.0, 0.0, 0.07]
        scene.set_needle_pose(elsewhere)
        assert scene.needle_arm is None
        scene.set_joint_positions("psm1", scene.home_q("psm1"))
        np.testing.assert_array_equal(scene.needle_pose(), elsewhere)
        scene.attach_needle("psm1")
        assert scene.needle_arm == "psm1"
        np.testing.assert_allclose(
            scene.needle_pose(), scene.arm_pose("psm1") @ spec.T_tip_needle, atol=1e-12
        )
    finally:
        _home(scene)


def test_needle_is_rendered_where_it_is(scene):
    _home(scene)
    try:
        verts = np.asarray(needle_mesh(scene.needle.radius).vertices)
        for T in (scene.needle_pose(), _in_view_needle_pose()):
            if T is not scene.needle_pose():
                scene.set_needle_pose(T)
            frame = scene.render_stereo()
            mask = frame.labels == scene.body_ids["needle"]
            assert mask.sum() > 100
            uv = scene.camera.project(verts @ T[:3, :3].T + T[:3, 3])
            vv, uu = np.nonzero(mask)
            assert uu.min() >= uv[:, 0].min() - 2 and uu.max() <= uv[:, 0].max() + 2
            assert vv.min() >= uv[:, 1].min() - 2 and vv.max() <= uv[:, 1].max() + 2
        away = np.eye(4)
        away[:3, 3] = [0.0, 0.0, -0.05]  # behind the camera
        scene.set_needle_pose(away)
        assert not np.any(scene.render_stereo().labels == scene.body_ids["needle"])
    finally:
        _home(scene)


def _in_view_needle_pose() -> np.ndarray:
    """The needle upright over the tissue centre, its plane facing the camera."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # axis toward the camera, body trailing up the image
    T[:3, 3] = [0.002, 0.004, 0.070]
    return T
