"""Visual meshes of the PSM and the curved suture needle, generated with trimesh.

Each PSM mesh is expressed in the DH frame of the link that carries it (see ``app.ik``):
frame 0 at the RCM with the yaw axis along z0 and the shaft along x0 at q = 0; frames 2 and 3
have the shaft along z; frame 4 has the wrist-pitch axis along z4 and the shaft along y4; frame 5
has the jaw axis along z5 and the wrist link along -x5; frame 6 sits at the gripper tip with the
jaws along -x6 back to the pivot. ``tools/build_assets.py`` writes them to ``assets/meshes``.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.creation import box, cylinder

from app.ik import A5, A6

SHAFT_RADIUS = 0.0042  # m, an 8 mm instrument
SHAFT_LENGTH = 0.40  # m, from the wrist back to the instrument housing
NEEDLE_WIRE_RADIUS = 0.0004  # m, a 0.8 mm gauge needle


def _segment(p0, p1, radius: float, sections: int = 24) -> trimesh.Trimesh:
    """A cylinder from point p0 to point p1 (3,)."""
    return cylinder(radius=radius, segment=np.array([p0, p1], dtype=float), sections=sections)


def _box(extents, center, rotation: np.ndarray | None = None) -> trimesh.Trimesh:
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    T[:3, 3] = center
    return box(extents=extents, transform=T)


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.util.concatenate(parts)


def psm_link_meshes() -> dict[str, trimesh.Trimesh]:
    """Visual meshes keyed by file stem, each in the frame of the link that carries it.

    The keys are ``<link>_<part>``; ``tools/build_assets.py`` maps them onto URDF links.
    """
    meshes: dict[str, trimesh.Trimesh] = {}

    # Frame 0 (remote_center): the set-up joint's end, far out along the yaw axis, and the
    # sterile cannula around the RCM.
    meshes["base_mount"] = _union(
        [
            _box([0.07, 0.07, 0.05], [0.0, 0.0, 0.305]),
            _segment([0, 0, 0.33], [0, 0, 0.40], 0.03),
        ]
    )
    meshes["base_cannula"] = _segment([-0.045, 0, 0], [0.012, 0, 0], 0.0058)

    # Frame 1 (yaw link): the column that turns about the yaw axis (y1 here) above the RCM.
    meshes["yaw_column"] = _union(
        [
            _segment([0, 0.16, 0], [0, 0.28, 0], 0.028, sections=32),
            _box([0.09, 0.045, 0.06], [-0.035, 0.16, 0.0]),
        ]
    )

    # Frame 2 (pitch link): the parallelogram and the insertion carriage rail alongside the shaft.
    rail_x = 0.032
    meshes["pitch_rail"] = _box([0.022, 0.04, 0.34], [rail_x, 0.0, -0.29])
    meshes["pitch_arms"] = _union(
        [
            _segment([rail_x, 0, -0.44], [0.16, 0, -0.08], 0.011),
            _segment([rail_x, 0, -0.25], [0.16, 0, 0.03], 0.011),
            _box([0.05, 0.05, 0.05], [0.16, 0.0, -0.03]),
        ]
    )

    # Frame 3 (insertion): the instrument shaft back from the wrist and its housing.
    meshes["instrument_shaft"] = _segment([0, 0, -SHAFT_LENGTH], [0, 0, -0.0035], SHAFT_RADIUS)
    meshes["instrument_housing"] = _union(
        [
            _box([0.05, 0.07, 0.09], [0.012, 0.0, -SHAFT_LENGTH - 0.045]),
            _segment([0, 0, -SHAFT_LENGTH - 0.005], [0, 0, -SHAFT_LENGTH + 0.01], 0.007),
        ]
    )

    # Frame 4 (roll): the clevis that carries the wrist-pitch pin (z4); the shaft runs along y4.
    clevis = [_segment([0, -0.0045, 0], [0, -0.0005, 0], SHAFT_RADIUS * 0.95)]
    for side in (-1.0, 1.0):
        clevis.append(_box([0.0045, 0.0045, 0.0012], [0.0, 0.0010, side * 0.0022]))
    clevis.append(_segment([0, 0, -0.0032], [0, 0, 0.0032], 0.0011, sections=16))
    meshes["wrist_clevis"] = _union(clevis)

    # Frame 5 (wrist pitch): the wrist link from o4 (-a5 along x5) to the jaw pivot pin (z5).
    meshes["wrist_link"] = _union(
        [
            _box([A5, 0.0036, 0.0030], [-A5 / 2, 0.0, 0.0]),
            _segment([0, 0, -0.0024], [0, 0, 0.0024], 0.0013, sections=16),
            _segment([-A5, 0, -0.0018], [-A5, 0, 0.0018], 0.0016, sections=16),
        ]
    )

    # Jaw links: pivot at their origin, jaw along +x to the tip (length a6), opening about y.
    meshes["jaw_upper"] = _jaw(+1.0)
    meshes["jaw_lower"] = _jaw(-1.0)
    return meshes


def _jaw(side: float) -> trimesh.Trimesh:
    """One tapered jaw in its own frame: pivot at the origin, tip at (a6, 0, 0), face at z = 0."""
    thick, width_root, width_tip = 0.0011, 0.0030, 0.0016
    xs = np.array([0.0, A6])
    ws = np.array([width_root, width_tip]) / 2
    verts = []
    for x, w in zip(xs, ws, strict=True):
        for y in (-w, w):
            for z in (0.00005 * side, (thick + 0.00005) * side):
                verts.append([x, y, z])
    faces = np.array(
        [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],
            [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
            [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
        ]
    )  # fmt: skip
    mesh = trimesh.Trimesh(np.array(verts), faces, process=True)
    mesh.fix_normals()
    hub = _segment([0, -0.0016, 0], [0, 0.0016, 0], 0.0012, sections=16)
    return _union([mesh, hub])


def needle_mesh(
    radius: float = 0.012, *, wire_radius: float = NEEDLE_WIRE_RADIUS, sections: int = 96
) -> trimesh.Trimesh:
    """A half-circle suture needle in its own frame, as a tube.

    The needle frame has its origin at the needle centre and z along the needle axis; the tip is
    at ``radius * x`` and the body trails behind it over the angles [-pi, 0] (along -y), tapering
    to a point at the tip. The suture end is at ``-radius * x``.
    """
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"needle radius should be a finite value > 0 m but got {radius}")
    phis = np.linspace(-np.pi, 0.0, sections)
    ring = 12
    angles = np.linspace(0, 2 * np.pi, ring, endpoint=False)
    # The wire's radius shrinks to zero over the last tenth of the arc: a sharp tip.
    taper = np.clip((0.0 - phis) / (0.1 * np.pi), 0.0, 1.0) * wire_radius
    verts = []
    for phi, w in zip(phis, taper, strict=True):
        radial = np.array([np.cos(phi), np.sin(phi), 0.0])
        axis = np.array([0.0, 0.0, 1.0])
        center = radius * radial
        for a in angles:
            verts.append(center + w * (np.cos(a) * radial + np.sin(a) * axis))
    verts = np.array(verts)
    faces = []
    for i in range(sections - 1):
        for j in range(ring):
            a, b = i * ring + j, i * ring + (j + 1) % ring
            c, d = a + ring, b + ring
            faces += [[a, c, b], [b, c, d]]
    # Close the suture end with a fan.
    cap_center = len(verts)
    verts = np.vstack([verts, radius * np.array([-1.0, 0.0, 0.0])])
    faces += [[cap_center, (j + 1) % ring, j] for j in range(ring)]
    mesh = trimesh.Trimesh(verts, np.array(faces), process=True)
    mesh.fix_normals()
    return mesh
