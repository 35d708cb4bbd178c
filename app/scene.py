"""The emulated surgical scene: stereo endoscope, tissue, two PSMs and the needle, in pybullet.

The world frame of the scene is the left camera's optical frame ``cam`` (x right, y down, z
forward), in metres. pybullet runs headless (DIRECT) and renders with its CPU TinyRenderer.

Camera model (checked by ``tests/test_scene.py``). Pixel ``(u, v)`` is column ``u``, row ``v`` of
the image, and pixel centres sit at integer coordinates; a point ``(X, Y, Z)`` projects to
``u = fx X / Z + cx``, ``v = fy Y / Z + cy`` with ``fx = fy = (width / 2) / tan(hfov / 2)`` and
``(cx, cy) = (width / 2, height / 2)``. That principal point is where TinyRenderer's symmetric
frustum puts it: it samples pixel ``u`` at viewport coordinate ``u`` of a viewport spanning
``[0, width]``. Its rows run bottom-up, so the projection matrix carries a one-row offset
(see ``StereoCamera.gl_projection``).

Stereo rig. The right camera is the left one translated by ``+baseline`` along x. Its sensor is
shifted by ``disparity_offset = fx * baseline / convergence`` pixels (the principal point moves
right), as in a converged stereo endoscope: the two views overlap fully at the working distance
instead of losing a ~64-px strip at the left edge that a parallel rig at 80 mm cannot match. A
point at depth ``Z`` then has disparity ``d = u_left - u_right = fx B / Z - disparity_offset``.

Cloud. ``SurgicalScene.point_cloud`` comes only from stereo matching of the rendered pair, never
from the z-buffer: OpenCV's StereoSGBM gives an integer-accurate disparity, then one windowed
Lucas-Kanade step per pixel, linearised at that integer shift, gives the sub-pixel part.
Disparity bias, from first principles, had three sources here, each removed at its root:

* SGBM's parabola fit locks to whole pixels on these renders: on a fronto-parallel plane at
  fractional disparity ``f`` its median error is ``-f`` (up to 0.4 px; a plane at one depth is
  how a single "+0.26 px" bias shows up). The Lucas-Kanade step replaces it.
* TinyRenderer samples textures at the nearest texel without filtering; with texels as large
  as pixels the renders themselves are locked to the texel grid (~0.03 px periodic bias even
  after the step). The 2048-texel texture makes texels ~0.4 px.
* A principal-point or row convention mismatch between the eyes would be a constant bias; the
  conventions above are tested against the z-buffer to 0.1 px.

What remains is measured at construction on a known target (a textured plane at four known
depths, rendered and matched by the same code) and subtracted: ``disparity_bias``, ~1e-3 px.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

from app import ik
from app.assets import asset
from app.meshes import needle_mesh
from app.planner import NeedleSpec
from app.portals import DEFAULT_PORTALS

# ---------------------------------------------------------------------------------------------
# Camera


@dataclass(frozen=True)
class StereoCamera:
    """The stereo endoscope: intrinsics of both eyes, baseline and convergence.

    Lengths in metres, angles in radians. ``convergence`` is the depth of zero disparity (the
    right sensor's shift); ``math.inf`` gives a parallel rig with identical intrinsics.
    ``near`` and ``far`` bound the renderer's depth range.
    """

    width: int = 640
    height: int = 480
    hfov: float = 0.70
    baseline: float = 0.0058
    convergence: float = 0.080
    near: float = 0.005
    far: float = 0.5

    def __post_init__(self) -> None:
        if not (isinstance(self.width, int) and isinstance(self.height, int)):
            raise ValueError(f"image size should be integers but got {self.width}x{self.height}")
        if self.width < 16 or self.height < 16:
            raise ValueError(
                f"image size should be at least 16x16 but got {self.width}x{self.height}"
            )
        if not 0 < self.hfov < math.pi:
            raise ValueError(f"hfov should be in (0, pi) rad but got {self.hfov}")
        if not (math.isfinite(self.baseline) and self.baseline > 0):
            raise ValueError(f"baseline should be a finite value > 0 m but got {self.baseline}")
        if not self.convergence > 0:
            raise ValueError(f"convergence should be > 0 m (or inf) but got {self.convergence}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far but got near={self.near}, far={self.far}")

    @property
    def fx(self) -> float:
        """Focal length in pixels, ``(width / 2) / tan(hfov / 2)``; fy is the same."""
        return (self.width / 2) / math.tan(self.hfov / 2)

    @property
    def fy(self) -> float:
        """Vertical focal length in pixels (square pixels: equal to fx)."""
        return self.fx

    @property
    def cx(self) -> float:
        """Principal point column of the left camera, ``width / 2`` (pixel centres at integers)."""
        return self.width / 2

    @property
    def cy(self) -> float:
        """Principal point row, ``height / 2``."""
        return self.height / 2

    @property
    def K(self) -> np.ndarray:
        """Left camera matrix (3, 3), pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def disparity_offset(self) -> float:
        """Right sensor shift in pixels, ``fx B / convergence`` (0 for a parallel rig)."""
        return self.fx * self.baseline / self.convergence

    @property
    def K_right(self) -> np.ndarray:
        """Right camera matrix (3, 3): the left one with cx moved by ``disparity_offset``."""
        K = self.K
        K[0, 2] += self.disparity_offset
        return K

    @property
    def vfov(self) -> float:
        """Vertical field of view, rad: ``2 atan((height / 2) / fy)``."""
        return 2.0 * math.atan((self.height / 2) / self.fy)

    @property
    def T_cam_right(self) -> np.ndarray:
        """Pose of the right camera's optical frame in the left one's (4, 4)."""
        T = np.eye(4)
        T[0, 3] = self.baseline
        return T

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixels of points in the left camera: (..., 3) m -> (..., 2) (u, v) px.

        Points at or behind the camera (z <= 0) give NaN.
        """
        pts = np.asarray(points_cam, dtype=float)
        if pts.ndim < 1 or pts.shape[-1] != 3:
            raise ValueError(f"points should have shape (..., 3) but got {pts.shape}")
        z = pts[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            zs = np.where(z > 0, z, np.nan)
            u = self.fx * pts[..., 0] / zs + self.cx
            v = self.fy * pts[..., 1] / zs + self.cy
        return np.stack([u, v], axis=-1)

    def ray(self, u: np.ndarray | float, v: np.ndarray | float) -> np.ndarray:
        """Unit viewing direction through pixel (u, v) of the left camera: (...) -> (..., 3)."""
        u, v = np.broadcast_arrays(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Depth z (m) of a disparity (px) on this rig: ``fx B / (d + disparity_offset)``."""
        d = np.asarray(disparity, dtype=float) + self.disparity_offset
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, self.fx * self.baseline / d, np.nan)

    def disparity_from_depth(self, z: np.ndarray) -> np.ndarray:
        """Disparity (px) of depth z (m): ``fx B / z - disparity_offset``."""
        return self.fx * self.baseline / np.asarray(z, dtype=float) - self.disparity_offset

    def gl_view(self, T_cam_eye: np.ndarray) -> list[float]:
        """pybullet view matrix (16 floats, column-major) of an eye at pose ``T_cam_eye``.

        OpenGL's camera looks along -z with y up; the optical frame looks along +z with y down,
        hence the flip of y and z.
        """
        V = np.diag([1.0, -1.0, -1.0, 1.0]) @ _inv(np.asarray(T_cam_eye, dtype=float))
        return V.T.reshape(-1).tolist()

    def gl_projection(self, K: np.ndarray) -> list[float]:
        """pybullet projection matrix (16 floats, column-major) reproducing pixel intrinsics K.

        TinyRenderer maps NDC x to viewport ``(x + 1) width / 2`` and samples column u there;
        its viewport y runs up and image row v is sampled at ``height - 1 - v``, hence ``cy + 1``.
        """
        W, H, n, f = self.width, self.height, self.near, self.far
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        P = np.zeros((4, 4))
        P[0, 0] = 2 * fx / W
        P[0, 2] = 1 - 2 * cx / W
        P[1, 1] = 2 * fy / H
        P[1, 2] = 2 * (cy + 1) / H - 1
        P[2, 2] = -(f + n) / (f - n)
        P[2, 3] = -2 * f * n / (f - n)
        P[3, 2] = -1.0
        return P.T.reshape(-1).tolist()

    def depth_from_zbuffer(self, zbuffer: np.ndarray) -> np.ndarray:
        """Metric z-depth (m) from the renderer's nonlinear [0, 1] depth buffer (1 = far)."""
        zb = np.asarray(zbuffer, dtype=float)
        n, f = self.near, self.far
        return f * n / (f - (f - n) * zb)


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of one rigid transform (4, 4)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


# ---------------------------------------------------------------------------------------------
# Tissue


@dataclass(frozen=True)
class TissueSurface:
    """The tissue as a smooth height field ``z = height(x, y)`` in the camera frame, metres.

    ``z = depth + s(x, y) - s(0, 0)`` with ``s`` a sum of Gaussian bumps
    ``(x_i, y_i, amplitude_i, sigma_i)``, a sinusoidal ripple and a large-radius dome, so the
    tissue sits exactly at ``depth`` on the optical axis. It spans ``|x| <= half_width``,
    ``|y| <= half_height``, and is meshed on a ``grid`` (columns, rows) of vertices.
    """

    depth: float = 0.080
    bumps: tuple[tuple[float, float, float, float], ...] = (
        (0.012, -0.009, 0.0030, 0.0090),
        (-0.016, 0.008, -0.0022, 0.0080),
        (0.019, 0.014, 0.0016, 0.0060),
        (-0.021, -0.013, 0.0014, 0.0070),
    )
    ripple: float = 0.0005
    ripple_wavelength: tuple[float, float] = (0.030, 0.036)
    dome_radius: float = 0.30
    half_width: float = 0.040
    half_height: float = 0.032
    grid: tuple[int, int] = (128, 96)

    def _terms(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """s(x, y) and its gradient (ds/dx, ds/dy), before the offset s(0, 0)."""
        s = (x**2 + y**2) / (2 * self.dome_radius)
        sx = x / self.dome_radius
        sy = y / self.dome_radius
        for bx, by, a, sig in self.bumps:
            g = a * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * sig**2))
            s = s + g
            sx = sx - g * (x - bx) / sig**2
            sy = sy - g * (y - by) / sig**2
        kx, ky = (2 * np.pi / w for w in self.ripple_wavelength)
        r = self.ripple
        s = s + r * np.sin(kx * x + 0.4) * np.cos(ky * y - 0.7)
        sx = sx + r * kx * np.cos(kx * x + 0.4) * np.cos(ky * y - 0.7)
        sy = sy - r * ky * np.sin(kx * x + 0.4) * np.sin(ky * y - 0.7)
        return s, sx, sy

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Tissue depth z (m) at camera-frame (x, y) (m); broadcasts: (...) -> (...)."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        s0 = self._terms(np.zeros(()), np.zeros(()))[0]
        return self.depth + self._terms(x, y)[0] - s0

    def gradient(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """(dz/dx, dz/dy) of the surface: (...) -> (..., 2)."""
        _, sx, sy = self._terms(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        return np.stack(np.broadcast_arrays(sx, sy), axis=-1)

    def normal(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Unit surface normal toward the camera (negative z): (...) -> (..., 3)."""
        g = self.gradient(x, y)
        n = np.concatenate([g, -np.ones_like(g[..., :1])], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """First hit of rays with the surface: (..., 3), (..., 3) -> (..., 3) points, m.

        Newton's method on ``o_z + t d_z - height(o_xy + t d_xy) = 0`` from the hit of the
        plane ``z = depth``; NaN where the ray misses the tissue patch or runs away from it.
        """
        o = np.asarray(origins, dtype=float)
        d = np.asarray(directions, dtype=float)
        o, d = np.broadcast_arrays(o, d)
        if o.shape[-1] != 3:
            raise ValueError(f"rays should have shape (..., 3) but got {o.shape}")
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.depth - o[..., 2]) / d[..., 2]
            for _ in range(30):  # quadratic convergence: a handful suffices, 30 is a safe cap
                pt = o + t[..., None] * d
                g = self.gradient(pt[..., 0], pt[..., 1])
                resid = pt[..., 2] - self.height(pt[..., 0], pt[..., 1])
                slope = d[..., 2] - g[..., 0] * d[..., 0] - g[..., 1] * d[..., 1]
                t = t - resid / slope
            pt = o + t[..., None] * d
            resid = pt[..., 2] - self.height(pt[..., 0], pt[..., 1])
        ok = (
            (t > 0)
            & (np.abs(resid) < 1e-9)
            & (np.abs(pt[..., 0]) <= self.half_width)
            & (np.abs(pt[..., 1]) <= self.half_height)
        )
        return np.where(ok[..., None], pt, np.nan)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Triangle mesh of the patch: vertices (V, 3), triangles (F, 3), uvs (V, 2), normals (V, 3).

        The texture maps onto the patch upright: its first column at x = -half_width, its first
        row at y = -half_height (the top of the endoscope image).
        Triangles wind so that their front faces the camera.
        """
        nx, ny = self.grid
        xs = np.linspace(-self.half_width, self.half_width, nx)
        ys = np.linspace(-self.half_height, self.half_height, ny)
        X, Y = np.meshgrid(xs, ys)
        verts = np.stack([X, Y, self.height(X, Y)], axis=-1).reshape(-1, 3)
        # TinyRenderer puts v = 0 at the PNG's last row: flip v so the PNG appears upright.
        uvs = np.stack([(X - xs[0]) / (xs[-1] - xs[0]), (ys[-1] - Y) / (ys[-1] - ys[0])], -1)
        normals = self.normal(X, Y).reshape(-1, 3)
        a = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).reshape(-1)
        b, c = a + 1, a + nx
        tris = np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, c + 1], -1)])
        return verts, tris, uvs.reshape(-1, 2), normals


# ---------------------------------------------------------------------------------------------
# Stereo matching


@dataclass(frozen=True)
class StereoMatcher:
    """Dense disparity of a rectified pair: SGBM for the integer part, then one Lucas-Kanade step.

    Disparities are in pixels, ``d = u_left - u_right``. SGBM searches
    ``[min_disparity, min_disparity + num_disparities)`` (on the default rig, depths of ~46 to
    ~107 mm) with its left-right check (``disp12_max_diff``), uniqueness test and speckle
    filter; the images are padded so that the whole frame is searched. The refinement
    minimises the windowed (``refine_window`` px square) squared difference between the
    (``presmooth_sigma``-blurred) left image and the right one shifted by a continuous amount,
    linearised at SGBM's rounded disparity. A pixel is dropped where that step exceeds
    ``max_refine_step`` px, where the window's mean squared horizontal gradient is below
    ``min_gradient_energy`` (grey levels^2 / px^2: too little texture), or where the mean
    squared difference left after the step exceeds ``max_residual`` (grey levels^2: the window
    straddles an occlusion). ``refine=False`` gives SGBM's own sub-pixel output unfiltered.
    """

    min_disparity: int = -16
    num_disparities: int = 64
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY
    refine: bool = True
    refine_window: int = 11
    presmooth_sigma: float = 0.8
    max_refine_step: float = 0.75
    min_gradient_energy: float = 0.5
    max_residual: float = 4.0

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(
                f"num_disparities should be a positive multiple of 16 but got {self.num_disparities}"
            )
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size should be odd and >= 1 but got {self.block_size}")
        if self.refine_window < 3 or self.refine_window % 2 == 0:
            raise ValueError(f"refine_window should be odd and >= 3 but got {self.refine_window}")

    def sgbm(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """SGBM disparity of two grey (H, W) uint8 images: (H, W) float32 px, NaN invalid."""
        lo, hi = self.min_disparity, self.min_disparity + self.num_disparities
        # OpenCV leaves the first `hi` and last `-lo` columns unmatched: pad them away.
        pad_l, pad_r = max(hi, 0), max(-lo, 0)
        L = cv2.copyMakeBorder(left, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
        R = cv2.copyMakeBorder(right, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
        bs = self.block_size
        sgbm = cv2.StereoSGBM_create(
            minDisparity=lo,
            numDisparities=self.num_disparities,
            blockSize=bs,
            P1=8 * bs * bs,
            P2=32 * bs * bs,
            disp12MaxDiff=self.disp12_max_diff,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window,
            speckleRange=self.speckle_range,
            mode=self.mode,
        )
        raw = sgbm.compute(L, R)[:, pad_l : pad_l + left.shape[1]]
        disp = raw.astype(np.float32) / 16.0
        disp[raw < lo * 16] = np.nan
        return disp

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity of a rectified pair: RGB or grey (H, W[, 3]) uint8 -> (H, W) float32, NaN."""
        left, right = _grey(left), _grey(right)
        if left.shape != right.shape:
            raise ValueError(f"left and right should match but got {left.shape}, {right.shape}")
        disp = self.sgbm(left, right)
        return self._refine(left, right, disp) if self.refine else disp

    def _refine(self, left: np.ndarray, right: np.ndarray, disp: np.ndarray) -> np.ndarray:
        """One windowed Lucas-Kanade step per pixel from SGBM's rounded disparity."""
        H, W = left.shape
        s = self.presmooth_sigma
        Lf = left.astype(np.float32)
        Rf = right.astype(np.float32)
        if s > 0:  # takes the edge off TinyRenderer's nearest-texel sampling
            Lf = cv2.GaussianBlur(Lf, (0, 0), s)
            Rf = cv2.GaussianBlur(Rf, (0, 0), s)
        Rx = cv2.Sobel(Rf, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)  # central difference
        valid = np.isfinite(disp)
        k = np.zeros((H, W), np.int32)
        k[valid] = np.rint(disp[valid]).astype(np.int32)
        out = np.full((H, W), np.nan, np.float32)
        win = (self.refine_window, self.refine_window)
        # Each integer shift is one whole-image pass: R(u - k) and its gradient against L(u).
        for shift in np.unique(k[valid]):
            rows = np.nonzero((k == shift).any(axis=1) & valid.any(axis=1))[0]
            r0 = max(rows.min() - win[0], 0)
            r1 = min(rows.max() + win[0] + 1, H)
            M = np.float32([[1, 0, shift], [0, 1, 0]])
            Rs = cv2.warpAffine(Rf[r0:r1], M, (W, r1 - r0), borderMode=cv2.BORDER_REPLICATE)
            Gs = cv2.warpAffine(Rx[r0:r1], M, (W, r1 - r0), borderMode=cv2.BORDER_REPLICATE)
            e = Rs - Lf[r0:r1]
            num = cv2.boxFilter(Gs * e, -1, win, normalize=False)
            den = cv2.boxFilter(Gs * Gs, -1, win, normalize=False)
            sse = cv2.boxFilter(e * e, -1, win, normalize=False)
            sel = (k[r0:r1] == shift) & valid[r0:r1]
            n_px = win[0] * win[1]
            with np.errstate(divide="ignore", invalid="ignore"):
                step = num / den
                # What is left of the squared difference after the step (linearised): large
                # where the window straddles an occlusion edge or the views disagree.
                residual = (sse - num * step) / n_px
            ok = (
                sel
                & (den > self.min_gradient_energy * n_px)
                & (np.abs(step) <= self.max_refine_step)
                & (residual <= self.max_residual)
            )
            block = out[r0:r1]
            block[ok] = shift + step[ok]
        return out


def _grey(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ValueError(f"images should be uint8 but got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim == 2:
        return img
    raise ValueError(f"images should have shape (H, W) or (H, W, 3) but got {img.shape}")


# ---------------------------------------------------------------------------------------------
# Values returned by the scene


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """One rendered stereo pair with its ground truth (arrays read-only).

    ``left``, ``right``: (H, W, 3) uint8 RGB. ``depth``: (H, W) float64, the left camera's
    z-depth in metres from the z-buffer (``inf`` where nothing was hit). ``labels``: (H, W)
    int32 pybullet body id per left pixel (-1 for background). ``tissue_mask``: (H, W) bool,
    the left pixels whose depth is the tissue's. ``version`` counts scene changes.
    """

    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    tissue_mask: np.ndarray
    version: int


@dataclass(frozen=True, eq=False)
class StereoCloud:
    """A point cloud from stereo: ``points`` (N, 3) m in ``cam``, ``colors`` (N, 3) uint8 RGB,
    ``pixels`` (N, 2) int32 (u, v) left pixel of each point, ``disparity`` (N,) float32 px."""

    points: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray
    disparity: np.ndarray

    def decimate(self, step: int) -> StereoCloud:
        """The points whose pixel lies on every ``step``-th row and column."""
        if not isinstance(step, int | np.integer) or step < 1:
            raise ValueError(f"step should be an integer >= 1 but got {step!r}")
        if step == 1:
            return self
        keep = (self.pixels[:, 0] % step == 0) & (self.pixels[:, 1] % step == 0)
        return StereoCloud(
            self.points[keep], self.colors[keep], self.pixels[keep], self.disparity[keep]
        )


# ---------------------------------------------------------------------------------------------
# The simulator


@dataclass
class _Arm:
    body: int
    T_cam_rcm: np.ndarray
    joints: list[int]  # pybullet joint indices of q1..q6
    jaws: list[int]
    tip_link: int
    q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    jaw: float = 0.0


ARM_NAMES = ("psm1", "psm2")

#: Each jaw opens by half the total jaw angle; its URDF limit is [0, 0.8] rad.
JAW_MAX = 1.6

_TISSUE_TEXTURE = ("textures", "tissue.png")
_NEEDLE_RGBA = (0.80, 0.82, 0.86, 1.0)


class SurgicalScene:
    """The one stateful simulator: tissue, two PSMs at their portals, the needle, the endoscope.

    ``arms`` maps arm names to ``T_cam_rcm`` (4, 4), the camera pose of each arm's DH frame 0;
    by default ``app.portals.DEFAULT_PORTALS``. The needle follows the gripper of ``psm1``
    (``T_cam_tip @ needle.T_tip_needle``) until ``set_needle_pose`` detaches it. Methods are
    thread-safe (one lock around pybullet).

    ``camera``, ``tissue``, ``needle`` (an ``app.planner.NeedleSpec``) and ``matcher`` default
    to their dataclasses' defaults. ``calibrate`` measures ``disparity_bias`` on a known target
    at construction (~0.8 s); without it the bias is taken as 0. The arms start at
    ``home_q``. Building takes ~2 s; a render plus a cloud ~0.2 s.
    """

    def __init__(
        self,
        *,
        camera: StereoCamera | None = None,
        tissue: TissueSurface | None = None,
        arms: Mapping[str, np.ndarray] | None = None,
        needle: NeedleSpec | None = None,
        matcher: StereoMatcher | None = None,
        calibrate: bool = True,
    ) -> None:
        if arms is None:
            arms = DEFAULT_PORTALS
        self.camera = camera if camera is not None else StereoCamera()
        self.tissue = tissue if tissue is not None else TissueSurface()
        self.matcher = matcher if matcher is not None else StereoMatcher()
        self.needle = needle if needle is not None else NeedleSpec()
        self._lock = threading.RLock()
        self._client = p.connect(p.DIRECT)
        self._version = 0
        self._last_frame: StereoFrame | None = None
        self._last_cloud: tuple[StereoFrame, StereoCloud] | None = None
        self.disparity_bias = 0.0

        self._tissue_body = _add_textured_mesh(
            self._client, *self.tissue.mesh(), asset(*_TISSUE_TEXTURE)
        )
        self._arms: dict[str, _Arm] = {}
        for name, T in arms.items():
            self._arms[name] = self._load_arm(np.asarray(T, dtype=float))

        self._needle_body = self._make_needle_body(self.needle)
        self._needle_arm: str | None = "psm1" if "psm1" in self._arms else None
        self._T_cam_needle = np.eye(4)

        for name in self._arms:
            self.set_joint_positions(name, self.home_q(name))
        if calibrate:
            self.disparity_bias = self.calibrate_disparity_bias()

    # -- arms ----------------------------------------------------------------------------------

    @property
    def body_ids(self) -> dict[str, int]:
        """pybullet body id of "tissue", "needle" and each arm: the values in ``labels``."""
        ids = {"tissue": self._tissue_body, "needle": self._needle_body}
        ids.update({name: arm.body for name, arm in self._arms.items()})
        return ids

    @property
    def arms(self) -> dict[str, np.ndarray]:
        """Arm name -> T_cam_rcm (4, 4) (copies)."""
        return {name: arm.T_cam_rcm.copy() for name, arm in self._arms.items()}

    def _arm(self, name: str) -> _Arm:
        try:
            return self._arms[name]
        except KeyError:
            raise ValueError(
                f"arm should be one of {sorted(self._arms)} but got {name!r}"
            ) from None

    def _load_arm(self, T_cam_rcm: np.ndarray) -> _Arm:
        if T_cam_rcm.shape != (4, 4) or not np.all(np.isfinite(T_cam_rcm)):
            raise ValueError(f"T_cam_rcm should be a finite (4, 4) array but got {T_cam_rcm}")
        c = self._client
        body = p.loadURDF(
            str(asset("urdf", "psm.urdf")),
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=c,
        )
        # pybullet places the base's inertial frame; put the root link frame at T_cam_rcm.
        info = p.getDynamicsInfo(body, -1, physicsClientId=c)
        T_link_inertial = _pose_matrix(info[3], info[4])
        pos, quat = _matrix_pose(T_cam_rcm @ T_link_inertial)
        p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=c)

        by_name: dict[str, int] = {}
        tip_link = -1
        jaws: list[int] = []
        for j in range(p.getNumJoints(body, physicsClientId=c)):
            ji = p.getJointInfo(body, j, physicsClientId=c)
            jname, jtype, child = ji[1].decode(), ji[2], ji[12].decode()
            if child == "tool_tip":
                tip_link = j
            if jtype == p.JOINT_FIXED:
                continue
            if "jaw" in jname:
                jaws.append(j)
            else:
                by_name[jname] = j
        missing = [n for n in ik.JOINT_NAMES if n not in by_name]
        if missing or tip_link < 0:
            raise ValueError(
                f"psm.urdf should have joints {ik.JOINT_NAMES} and a tool_tip link; "
                f"missing {missing or ['tool_tip']}"
            )
        return _Arm(body, T_cam_rcm.copy(), [by_name[n] for n in ik.JOINT_NAMES], jaws, tip_link)

    def home_q(self, arm: str) -> np.ndarray:
        """A rest configuration (6,): the shaft at q1 = q2 = 0 with the tip ~20 mm short of the
        tissue along it (or mid-insertion if the shaft misses the tissue)."""
        a = self._arm(arm)
        hit = self.tissue.intersect(a.T_cam_rcm[:3, 3], a.T_cam_rcm[:3, 0])
        if np.all(np.isfinite(hit)):
            d3 = np.linalg.norm(hit - a.T_cam_rcm[:3, 3]) - ik.A5 - ik.A6 - 0.020
        else:
            d3 = float(np.mean(ik.JOINT_LIMITS[2]))
        d3 = float(np.clip(d3, *ik.JOINT_LIMITS[2]))
        return np.array([0.0, 0.0, d3, 0.0, 0.0, 0.0])

    def set_joint_positions(self, arm: str, q: np.ndarray, *, jaw: float | None = None) -> None:
        """Moves ``arm`` to joints q (6,) (rad, rad, m, rad, rad, rad), optionally the jaw
        opening angle ``jaw`` (rad, total, in [0, 1.6]); the needle follows if attached."""
        a = self._arm(arm)
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q should be a finite array of shape (6,) but got {q!r}")
        bad = ik.violated_joints(q, tol=1e-6)
        if bad:
            raise ValueError(f"q of {arm} is outside the joint limits: {', '.join(bad)}")
        if jaw is not None and not (math.isfinite(jaw) and 0.0 <= jaw <= JAW_MAX):
            raise ValueError(f"jaw should be an angle in [0, {JAW_MAX}] rad but got {jaw}")
        with self._lock:
            for j, value in zip(a.joints, q, strict=True):
                p.resetJointState(a.body, j, float(value), physicsClientId=self._client)
            a.q = q.copy()
            if jaw is not None:
                for j in a.jaws:
                    p.resetJointState(a.body, j, jaw / 2, physicsClientId=self._client)
                a.jaw = float(jaw)
            self._version += 1
            if self._needle_arm == arm:
                self._place_needle(self.arm_pose(arm) @ self.needle.T_tip_needle)

    def joint_positions(self, arm: str) -> np.ndarray:
        """The joints q (6,) of ``arm`` as pybullet reports them."""
        a = self._arm(arm)
        with self._lock:
            states = p.getJointStates(a.body, a.joints, physicsClientId=self._client)
        return np.array([s[0] for s in states])

    def jaw_angle(self, arm: str) -> float:
        """Total jaw opening of ``arm`` (rad), from pybullet's joint states."""
        a = self._arm(arm)
        with self._lock:
            states = p.getJointStates(a.body, a.jaws, physicsClientId=self._client)
        return float(sum(s[0] for s in states))

    def arm_pose(self, arm: str) -> np.ndarray:
        """T_cam_tip (4, 4): the gripper-tip frame of ``arm`` from pybullet's link state."""
        a = self._arm(arm)
        with self._lock:
            st = p.getLinkState(
                a.body, a.tip_link, computeForwardKinematics=True, physicsClientId=self._client
            )
        return _pose_matrix(st[4], st[5])

    # -- needle --------------------------------------------------------------------------------

    def _make_needle_body(self, needle: NeedleSpec) -> int:
        nm = needle_mesh(needle.radius)
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=np.asarray(nm.vertices).tolist(),
            indices=np.asarray(nm.faces).reshape(-1).tolist(),
            normals=np.asarray(nm.vertex_normals).tolist(),
            rgbaColor=_NEEDLE_RGBA,
            physicsClientId=self._client,
        )
        return p.createMultiBody(baseVisualShapeIndex=vis, physicsClientId=self._client)

    def set_needle(self, needle: NeedleSpec) -> None:
        """Swaps in another needle (radius, grasp): rebuilt, and held as the old one was."""
        if not isinstance(needle, NeedleSpec):
            raise ValueError(f"needle should be a NeedleSpec but got {type(needle).__name__}")
        with self._lock:
            if needle == self.needle:
                return
            p.removeBody(self._needle_body, physicsClientId=self._client)
            self.needle = needle
            self._needle_body = self._make_needle_body(needle)
            if self._needle_arm is not None:
                self._place_needle(self.arm_pose(self._needle_arm) @ needle.T_tip_needle)
            else:
                self._place_needle(self._T_cam_needle)
            self._version += 1

    def _place_needle(self, T_cam_needle: np.ndarray) -> None:
        pos, quat = _matrix_pose(T_cam_needle)
        p.resetBasePositionAndOrientation(
            self._needle_body, pos, quat, physicsClientId=self._client
        )
        self._T_cam_needle = T_cam_needle.copy()

    def set_needle_pose(self, T_cam_needle: np.ndarray) -> None:
        """Detaches the needle from the gripper and puts it at ``T_cam_needle`` (4, 4)."""
        T = np.asarray(T_cam_needle, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_cam_needle should be a finite (4, 4) array but got {T!r}")
        if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ValueError("T_cam_needle's rotation should be orthonormal")
        with self._lock:
            self._needle_arm = None
            self._place_needle(T)
            self._version += 1

    def attach_needle(self, arm: str = "psm1") -> None:
        """Puts the needle back in ``arm``'s gripper, at ``T_cam_tip @ needle.T_tip_needle``."""
        self._arm(arm)
        with self._lock:
            self._needle_arm = arm
            self._place_needle(self.arm_pose(arm) @ self.needle.T_tip_needle)
            self._version += 1

    @property
    def needle_arm(self) -> str | None:
        """The arm holding the needle, or None when it was detached."""
        return self._needle_arm

    def needle_pose(self) -> np.ndarray:
        """T_cam_needle (4, 4): where the needle is now."""
        return self._T_cam_needle.copy()

    # -- tissue ground truth -------------------------------------------------------------------

    def tissue_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """True tissue depth z (m) at camera-frame (x, y) (m): (...) -> (...)."""
        return self.tissue.height(x, y)

    def tissue_normal(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """True unit normal toward the camera (negative z) at (x, y): (...) -> (..., 3)."""
        return self.tissue.normal(x, y)

    def tissue_point_from_pixel(self, u: np.ndarray | float, v: np.ndarray | float) -> np.ndarray:
        """Where the left camera's ray through pixel (u, v) meets the true tissue: (...) ->
        (..., 3) m, NaN where it misses the tissue patch."""
        d = self.camera.ray(u, v)
        return self.tissue.intersect(np.zeros(3), d)

    # -- rendering -----------------------------------------------------------------------------

    def render_stereo(self) -> StereoFrame:
        """Renders the pair now: left, right (H, W, 3) uint8 and the left z-depth (H, W) m."""
        with self._lock:
            left, right, zbuf, labels = _render_pair(self._client, self.camera)
            depth = self.camera.depth_from_zbuffer(zbuf)
            depth[labels < 0] = np.inf
            frame = StereoFrame(
                left=_frozen(left),
                right=_frozen(right),
                depth=_frozen(depth),
                labels=_frozen(labels),
                tissue_mask=_frozen(labels == self._tissue_body),
                version=self._version,
            )
            self._last_frame = frame
            return frame

    @property
    def last_frame(self) -> StereoFrame | None:
        """The most recent render, or None."""
        return self._last_frame

    def _current_frame(self) -> StereoFrame:
        frame = self._last_frame
        if frame is None or frame.version != self._version:
            frame = self.render_stereo()
        return frame

    def disparity(self, *, render: StereoFrame | None = None) -> np.ndarray:
        """Matched disparity of a render (default: the current scene): (H, W) float32 px, NaN
        where invalid, with the calibrated bias removed."""
        frame = render if render is not None else self._current_frame()
        return self.matcher.compute(frame.left, frame.right) - np.float32(self.disparity_bias)

    def point_cloud_with_pixels(
        self, *, step: int = 1, render: StereoFrame | None = None
    ) -> StereoCloud:
        """The stereo cloud of a render (default: the current scene, re-rendered only if the
        scene changed) with each point's left pixel; cached per render."""
        with self._lock:
            frame = render if render is not None else self._current_frame()
            cached = self._last_cloud
            if cached is not None and cached[0] is frame:
                return cached[1].decimate(step)
        cloud = self.cloud_from_disparity(self.disparity(render=frame), frame)
        with self._lock:
            self._last_cloud = (frame, cloud)
        return cloud.decimate(step)

    def point_cloud(
        self, *, step: int = 1, render: StereoFrame | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) float64 m in ``cam``, colors (N, 3) uint8) from stereo matching."""
        cloud = self.point_cloud_with_pixels(step=step, render=render)
        return cloud.points, cloud.colors

    def cloud_from_disparity(self, disparity: np.ndarray, frame: StereoFrame) -> StereoCloud:
        """Triangulates a disparity map (H, W) px against the left image of ``frame``."""
        cam = self.camera
        disparity = np.asarray(disparity, dtype=np.float32)
        z = cam.depth_from_disparity(disparity)
        ok = np.isfinite(z) & (z > cam.near) & (z < cam.far)
        v, u = np.nonzero(ok)
        zz = z[v, u]
        pts = np.stack([(u - cam.cx) * zz / cam.fx, (v - cam.cy) * zz / cam.fy, zz], axis=-1)
        return StereoCloud(
            points=pts,
            colors=frame.left[v, u].copy(),
            pixels=np.stack([u, v], axis=-1).astype(np.int32),
            disparity=disparity[v, u],
        )

    # -- calibration ---------------------------------------------------------------------------

    def calibrate_disparity_bias(self) -> float:
        """Mean disparity error (px) of the matcher on a known target, to subtract.

        The target is a fronto-parallel plane with the tissue texture, in a separate pybullet
        world, at four depths whose true disparities have fractional parts 0, 1/4, 1/2 and 3/4
        (interpolation errors are periodic in disparity and cancel over a period, while any
        constant error, e.g. from mismatched principal points, remains).
        """
        cam = self.camera
        client = p.connect(p.DIRECT)
        try:
            hw, hh = 0.06, 0.045
            verts = np.array([[-hw, -hh, 0], [hw, -hh, 0], [-hw, hh, 0], [hw, hh, 0]], float)
            tris = np.array([[0, 2, 1], [1, 2, 3]])
            uvs = np.array([[0, 1], [1, 1], [0, 0], [1, 0]], float)
            normals = np.tile([0.0, 0.0, -1.0], (4, 1))
            body = _add_textured_mesh(client, verts, tris, uvs, normals, asset(*_TISSUE_TEXTURE))
            d0 = round(float(cam.disparity_from_depth(self.tissue.depth)))
            errors = []
            for frac in (0.0, 0.25, 0.5, 0.75):
                d_true = d0 + frac
                z = float(cam.depth_from_disparity(d_true))
                p.resetBasePositionAndOrientation(
                    body, [0, 0, z], [0, 0, 0, 1], physicsClientId=client
                )
                left, right, _, _ = _render_pair(client, cam, segmentation=False)
                disp = self.matcher.compute(left, right)
                m = 48  # keep away from the borders
                errors.append(np.nanmedian(disp[m:-m, m:-m]) - d_true)
        finally:
            p.disconnect(physicsClientId=client)
        return float(np.mean(errors))

    # -- lifetime ------------------------------------------------------------------------------

    def close(self) -> None:
        """Disconnects pybullet; the scene is unusable afterwards."""
        with self._lock:
            if self._client >= 0:
                p.disconnect(physicsClientId=self._client)
                self._client = -1

    def __enter__(self) -> SurgicalScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# pybullet helpers


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _pose_matrix(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    T[:3, 3] = pos
    return T


def _matrix_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    """pybullet (position, quaternion xyzw) of a rigid transform (4, 4)."""
    R = T[:3, :3]
    # Shepperd's method: the largest of the four squared components sets the branch.
    tr = np.trace(R)
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        w = math.sqrt(1.0 + tr) / 2
        x, y, z = (
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
        )
    elif i == 1:
        x = math.sqrt(1.0 + 2 * R[0, 0] - tr) / 2
        w, y, z = (
            (R[2, 1] - R[1, 2]) / (4 * x),
            (R[0, 1] + R[1, 0]) / (4 * x),
            (R[0, 2] + R[2, 0]) / (4 * x),
        )
    elif i == 2:
        y = math.sqrt(1.0 + 2 * R[1, 1] - tr) / 2
        w, x, z = (
            (R[0, 2] - R[2, 0]) / (4 * y),
            (R[0, 1] + R[1, 0]) / (4 * y),
            (R[1, 2] + R[2, 1]) / (4 * y),
        )
    else:
        z = math.sqrt(1.0 + 2 * R[2, 2] - tr) / 2
        w, x, y = (
            (R[1, 0] - R[0, 1]) / (4 * z),
            (R[0, 2] + R[2, 0]) / (4 * z),
            (R[1, 2] + R[2, 1]) / (4 * z),
        )
    return [float(v) for v in T[:3, 3]], [float(x), float(y), float(z), float(w)]


def _add_textured_mesh(
    client: int,
    vertices: np.ndarray,
    triangles: np.ndarray,
    uvs: np.ndarray,
    normals: np.ndarray,
    texture: Path,
) -> int:
    """A static visual-only body from a triangle mesh with a texture; returns its body id."""
    vis = p.createVisualShape(
        p.GEOM_MESH,
        vertices=vertices.tolist(),
        indices=triangles.reshape(-1).tolist(),
        uvs=uvs.tolist(),
        normals=normals.tolist(),
        physicsClientId=client,
    )
    body = p.createMultiBody(baseVisualShapeIndex=vis, physicsClientId=client)
    tex = p.loadTexture(str(texture), physicsClientId=client)
    p.changeVisualShape(
        body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=client
    )
    return body


# The endoscope carries its own light: from just above the lens, so the tissue is evenly lit
# and shading follows its shape; no specular term, which would differ between the two eyes.
_LIGHT = {
    "lightDirection": [0.15, -0.35, -1.0],
    "lightColor": [1.0, 1.0, 1.0],
    "lightAmbientCoeff": 0.55,
    "lightDiffuseCoeff": 0.5,
    "lightSpecularCoeff": 0.0,
    "shadow": 0,
}


def _render_pair(
    client: int, cam: StereoCamera, *, segmentation: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(left RGB, right RGB, left z-buffer in [0, 1], left body labels or None)."""
    W, H = cam.width, cam.height
    out = []
    for T_eye, K, seg in ((np.eye(4), cam.K, segmentation), (cam.T_cam_right, cam.K_right, False)):
        _, _, rgba, zbuf, labels = p.getCameraImage(
            W,
            H,
            viewMatrix=cam.gl_view(T_eye),
            projectionMatrix=cam.gl_projection(K),
            renderer=p.ER_TINY_RENDERER,
            flags=0 if seg else p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=client,
            **_LIGHT,
        )
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[..., :3])
        out.append((rgb, np.asarray(zbuf, dtype=np.float64).reshape(H, W), labels))
    (left, zbuf, labels), (right, _, _) = out
    labels = np.asarray(labels, dtype=np.int32).reshape(H, W) if segmentation else None
    return left, right, zbuf, labels
