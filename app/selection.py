"""From the operator's gestures to an entry point: ray picking, box selection, patch fitting.

Pure functions over the stereo cloud (N, 3) in the camera frame, metres. The entry is the
centroid of the selected patch after statistical outlier removal (open3d), and the normal is the
patch's smallest principal direction, turned toward the camera, as in the paper's HMI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from app._o3d import o3d

PICK_RADIUS = 0.0015  # m: the cloud point must lie this close to the click ray
PATCH_RADIUS = 0.0025  # m: a click selects the patch within this radius of the picked point
MIN_POINTS = 12  # the fewest points that give a trustworthy centroid and normal


class SelectionError(ValueError):
    """The operator's selection cannot give an entry; the message says what to do instead."""


@dataclass(frozen=True)
class ViewCamera:
    """A browser view: ``R`` (3, 3) and ``t`` (3,) of T_world_view (OpenCV optical axes),
    ``fov`` the vertical field of view (rad), ``aspect`` width over height."""

    R: np.ndarray
    t: np.ndarray
    fov: float
    aspect: float

    @staticmethod
    def from_client(client: Any, *, fallback: Any) -> ViewCamera:
        """The client's camera, or the endoscope (``fallback``: a StereoCamera) without one."""
        cam = getattr(client, "camera", None)
        if cam is None:
            return ViewCamera(
                np.eye(3), np.zeros(3), fallback.vfov, fallback.width / fallback.height
            )
        w, x, y, z = (float(v) for v in cam.wxyz)
        t, fov, aspect = np.asarray(cam.position, float), float(cam.fov), float(cam.aspect)
        values = np.r_[w, x, y, z, t, fov, aspect]
        if (
            t.shape != (3,)
            or not np.all(np.isfinite(values))
            or w * w + x * x + y * y + z * z < 1e-12
        ):
            raise SelectionError("the browser sent an invalid camera; drag the box again")
        if not (0 < fov < math.pi and aspect > 0):
            raise SelectionError(f"the browser's camera has fov {fov} and aspect {aspect}")
        return ViewCamera(_quat_matrix(w, x, y, z), t, fov, aspect)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised screen coordinates (N, 2) in 0..1 (top-left origin), and depth (N,)."""
        p = (points - self.t) @ self.R
        f = 0.5 / math.tan(self.fov / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack(
                [0.5 + p[:, 0] / p[:, 2] * f / self.aspect, 0.5 + p[:, 1] / p[:, 2] * f], axis=-1
            )
        return uv, p[:, 2]

    def ray(self, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
        """The world ray (origin, unit direction) through normalised screen point (u, v)."""
        f = 0.5 / math.tan(self.fov / 2)
        d = self.R @ np.array([(u - 0.5) * self.aspect / f, (v - 0.5) / f, 1.0])
        return self.t.copy(), d / np.linalg.norm(d)


def _quat_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def nearest_to_ray(
    points: np.ndarray, origin: np.ndarray, direction: np.ndarray
) -> tuple[int | None, float]:
    """Index of the point (N, 3) nearest the ray in front of its origin, and that distance.

    Among the points within PICK_RADIUS of the ray, only those on the first surface it meets
    (within 3 mm of the nearest along it) compete, and the one nearest the ray wins. (None, inf)
    when no point lies ahead of the origin.
    """
    if len(points) == 0:
        return None, math.inf
    d = direction / np.linalg.norm(direction)
    rel = points - origin
    along = rel @ d
    perp = np.linalg.norm(rel - along[:, None] * d, axis=-1)
    perp[along <= 0] = np.inf
    close = np.flatnonzero(perp <= PICK_RADIUS)
    if len(close):
        first = close[along[close] <= along[close].min() + 0.003]
        k = int(first[np.argmin(perp[first])])
    else:
        k = int(np.argmin(perp))
    return (None, math.inf) if not np.isfinite(perp[k]) else (k, float(perp[k]))


def patch_around(points: np.ndarray, center: np.ndarray, radius: float = PATCH_RADIUS):
    """The points (M, 3) within ``radius`` of ``center``."""
    return points[np.linalg.norm(points - center, axis=-1) <= radius]


def points_in_box(points: np.ndarray, camera: ViewCamera, lo: np.ndarray, hi: np.ndarray):
    """Mask (N,) of the points whose projection lies in the box [lo, hi] (normalised coords)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != (2,) or hi.shape != (2,) or not np.all(np.isfinite(np.r_[lo, hi])):
        raise SelectionError("the browser sent an invalid box; drag it again")
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    uv, depth = camera.project(points)
    return (depth > 0) & np.all((uv >= lo) & (uv <= hi), axis=-1)


def fit_entry(patch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry (3,) and unit normal (3,) toward the camera from a patch (M, 3) of the cloud."""
    patch = np.asarray(patch, dtype=float)
    if len(patch) < MIN_POINTS:
        raise SelectionError(
            f"the selection holds {len(patch)} cloud points and at least {MIN_POINTS} are "
            "needed; draw a larger box over the tissue or click on it"
        )
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(patch))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=min(20, len(patch) - 1), std_ratio=2.0)
    inliers = patch[np.asarray(kept, dtype=int)]
    if len(inliers) < MIN_POINTS:
        raise SelectionError(
            f"only {len(inliers)} of the {len(patch)} selected points are consistent; select a "
            "smoother patch of tissue"
        )
    centroid = inliers.mean(axis=0)
    cov = np.cov((inliers - centroid).T)
    eigvals, eigvecs = np.linalg.eigh(cov)
    normal = eigvecs[:, 0]
    if eigvals[1] < 1e-12:
        raise SelectionError("the selected points lie on a line; select an area of tissue")
    if normal @ centroid > 0:  # the camera is at the origin: face it
        normal = -normal
    normal /= np.linalg.norm(normal)
    # On curved tissue the centroid of a large patch lies off the surface: move it along the
    # normal onto the points that surround its axis.
    rel = inliers - centroid
    lateral = np.linalg.norm(rel - np.outer(rel @ normal, normal), axis=-1)
    near = lateral <= max(0.0005, np.sort(lateral)[min(len(lateral) - 1, MIN_POINTS)])
    entry = centroid + normal * float(np.median(rel[near] @ normal))
    return entry, normal
