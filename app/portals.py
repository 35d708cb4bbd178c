"""Portal placement: where each PSM's remote centre of motion sits relative to the endoscope.

A portal is the camera pose of an arm's DH frame 0, ``T_cam_rcm``. ``portal_pose`` builds it from
the RCM's position around a target on the tissue: the shaft at q = 0 (x0) points from the RCM to
the target, so the target sits mid-range in yaw and pitch, and ``roll`` turns the yaw axis z0
about the shaft, from "away from the tissue" (roll 0).
"""

from __future__ import annotations

import math

import numpy as np

#: The task site: the tissue point at the centre of the endoscope's view, cam frame, m.
TASK_SITE = np.array([0.0, 0.0, 0.080])


def portal_pose(
    target: np.ndarray,
    distance: float,
    azimuth: float,
    elevation: float,
    roll: float,
) -> np.ndarray:
    """T_cam_rcm (4, 4) of an RCM ``distance`` m from ``target``.

    ``azimuth`` (rad) is the direction of the RCM about the camera's optical axis (0 = image
    right, pi/2 = image down); ``elevation`` (rad) is the shaft's angle above the tissue plane
    z = const (pi/2 looks straight down the optical axis).
    """
    target = np.asarray(target, dtype=float)
    horizontal = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    toward_camera = np.array([0.0, 0.0, -1.0])
    offset = math.cos(elevation) * horizontal + math.sin(elevation) * toward_camera
    p = target + distance * offset
    x0 = -offset
    w1 = toward_camera - x0 * (toward_camera @ x0)
    if np.linalg.norm(w1) < 1e-9:  # the shaft along the optical axis: take image-up
        w1 = np.array([0.0, -1.0, 0.0])
    w1 /= np.linalg.norm(w1)
    w2 = np.cross(x0, w1)
    z0 = math.cos(roll) * w1 + math.sin(roll) * w2
    y0 = np.cross(z0, x0)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x0, y0, z0])
    T[:3, 3] = p
    return T


#: The default scene's portals, chosen by ``tools/search_defaults.py`` (12 cm from the task
#: site, shafts 45 degrees above the tissue, psm1 from the image's left, psm2 from its right):
#: with the default grasp they leave about 30% of the exits viable for entries across the task
#: region, for each arm, so the exit map is informative.
DEFAULT_PORTALS: dict[str, np.ndarray] = {
    "psm1": portal_pose(TASK_SITE, 0.12, math.radians(170), math.radians(45), math.radians(45)),
    "psm2": portal_pose(TASK_SITE, 0.12, math.radians(-20), math.radians(45), math.radians(45)),
}
for _T in DEFAULT_PORTALS.values():
    _T.setflags(write=False)
