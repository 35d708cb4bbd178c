"""Visual meshes of the PSM and the curved suture needle, generated with trimesh.

Each PSM mesh is expressed in the DH frame of the link that carries it (see ``app.ik``):
frame 0 at the RCM with the yaw axis along z0 and the shaft along x0 at q = 0; frames 2 and 3
have the shaft along z; frame 4 has the wrist-pitch axis along z4 and the shaft along y4; frame 5
has the jaw axis along z5 and the wrist link along -x5; frame 6 sits at the gripper tip with the
jaws along -x6 back to the pivot. The jaw links pivot at their origin (the jaw pin, along y)
with the jaw along +x to the tip at (a6, 0, 0), the upper jaw on z > 0 and the lower on z < 0.
In frame 5 the wrist-pitch pin at o4 = (-a5, 0, 0) runs along y5 (= -z4).
``tools/build_assets.py`` writes them to ``assets/meshes``.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.creation import box, cylinder

from app.ik import A5, A6

SHAFT_RADIUS = 0.0042  # m, an 8 mm instrument
SHAFT_LENGTH = 0.40  # m, from the wrist back to the instrument housing
NEEDLE_WIRE_RADIUS = 0.0004  # m, a 0.8 mm gauge needle

# The EndoWrist, in metres: the clevises are as thick as the shaft; each carries its pin in a
# slot, and each part's end is rounded about the pin it turns on, within the clearance it needs.
CLEVIS_RADIUS = SHAFT_RADIUS  # the wrist-pitch clevis (roll link), on the shaft's axis
WRIST_RADIUS = 0.0040  # the wrist link, a shade thinner so the joint line shows
PIN_RADIUS = 0.00072
PITCH_SLOT = 0.0017  # half-width of the roll clevis's slot (along z4)
JAW_SLOT = 0.0013  # half-width of the wrist link's distal slot (along z5)
END_RADIUS = 0.0031  # rounding of each part's end about its pin
CLEARANCE = 0.0034  # where a part's full section starts, measured from the pin it meets
JAW_GAP = 0.00006  # each jaw's closing face sits this far off z = 0
SHAFT_END = -0.0070  # z3 where the black shaft meets the metal clevis
WRIST_MAX_EDGE = 0.003  # m, the longest triangle edge there
WRIST_SECTIONS = 32  # facets round the wrist's cylinders: it fills the endoscope's view up close

# Frame-2 layout of the arm, (u, h) = (z2, x2) in the pitch plane, metres: u along the shaft
# (the RCM at 0, the patient at u > 0), h perpendicular to it on the yaw axis's side.
SPAR_H, SPAR_U = 0.046, (-0.53, -0.058)  # the insertion spar's centre line and its ends
SPAR_SECTION = (0.032, 0.042)  # its height (along h) and width (along y2)
LINK_TOP_R, LINK_TOP_PHI = 0.200, 0.30  # top pivots at radius R and angles +-phi from h
LINK_RUN = 0.30  # how far (along u) each long link runs from the spar to the top
YAW_ARC = (0.214, 0.240, 0.62)  # the yaw link's guide arc: radii and half angle about y1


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


def _solid(op: str, meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """A boolean ``op`` ("union", "intersection" or "difference") of watertight meshes."""
    fn = getattr(trimesh.boolean, op)
    out = fn(meshes, engine="manifold")
    out.merge_vertices()
    out.fix_normals()
    return out


def _split_long_edges(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """Bisects every edge longer than ``max_edge`` (at its midpoint) until none is, keeping the
    mesh watertight: the boolean results' long slivers would each cost TinyRenderer a scan of a
    large screen box when the wrist fills the endoscope's view."""
    verts, faces = np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces)
    for _ in range(12):
        edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)
        lengths = np.linalg.norm(verts[edges[..., 0]] - verts[edges[..., 1]], axis=-1)
        split = lengths > max_edge
        if not split.any():
            break
        unique, inverse = np.unique(edges[split], axis=0, return_inverse=True)
        mids = len(verts) + np.arange(len(unique))
        verts = np.vstack([verts, verts[unique].mean(axis=1)])
        mid = np.full(split.shape, -1)
        mid[split] = mids[inverse.ravel()]
        out = []
        for f, m, sp in zip(faces, mid, split, strict=True):
            n = int(sp.sum())
            if n == 0:
                out.append(f)
                continue
            k = int(np.argmax(sp)) if n == 1 else int(np.argmin(sp)) + 1 if n == 2 else 0
            v0, v1, v2 = f[k % 3], f[(k + 1) % 3], f[(k + 2) % 3]
            m0, m1, m2 = m[k % 3], m[(k + 1) % 3], m[(k + 2) % 3]
            if n == 1:
                out += [[v0, m0, v2], [m0, v1, v2]]
            elif n == 2:
                out += [[m0, v1, m1], [v0, m0, m1], [v0, m1, v2]]
            else:
                out += [[v0, m0, m2], [m0, v1, m1], [m2, m1, v2], [m0, m1, m2]]
        faces = np.array(out)
    return trimesh.Trimesh(verts, faces, process=True)


# Maps a plate's local (a, b, c) onto frame 2 (x2, y2, z2) = (b, c, a): profiles drawn in the
# pitch plane as (u, h), extruded across it along y2.
_PITCH_PLANE = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _plate(polygon, c0: float, c1: float, rotation: np.ndarray | None = None) -> trimesh.Trimesh:
    """A shapely polygon in the local xy plane extruded from z = c0 to c1, then rotated."""
    mesh = trimesh.creation.extrude_polygon(polygon, c1 - c0)
    mesh.apply_translation([0.0, 0.0, c0])
    if rotation is not None:
        T = np.eye(4)
        T[:3, :3] = rotation
        mesh.apply_transform(T)
    return mesh


def _rounded_rect(x0: float, y0: float, x1: float, y1: float, r: float, segs: int = 3):
    from shapely.geometry import box as sbox

    return sbox(x0 + r, y0 + r, x1 - r, y1 - r).buffer(r, quad_segs=segs)


def _stadium(p0, p1, width: float, segs: int = 6):
    from shapely.geometry import LineString

    return LineString([p0, p1]).buffer(width / 2, quad_segs=segs)


def _arc_band(r0: float, r1: float, phi0: float, phi1: float, n: int = 24):
    """An annulus sector in the xy plane, angles measured from +y toward +x."""
    from shapely.geometry import Polygon

    phis = np.linspace(phi0, phi1, n)
    outer = np.column_stack([r1 * np.sin(phis), r1 * np.cos(phis)])
    inner = np.column_stack([r0 * np.sin(phis[::-1]), r0 * np.cos(phis[::-1])])
    return Polygon(np.vstack([outer, inner]))


def _revolve(profile, axis_from, axis_to, sections: int = 32) -> trimesh.Trimesh:
    """A solid of revolution: ``profile`` is [(s, r), ...] along the axis from ``axis_from``
    (s = 0) toward ``axis_to``, starting and ending on the axis (r = 0)."""
    pts = np.asarray(profile, dtype=float)
    mesh = trimesh.creation.revolve(pts[:, ::-1], sections=sections)  # (r, s) about z
    p0, p1 = np.asarray(axis_from, dtype=float), np.asarray(axis_to, dtype=float)
    z = (p1 - p0) / np.linalg.norm(p1 - p0)
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], z)
    T[:3, 3] = p0
    mesh.apply_transform(T)
    mesh.fix_normals()
    return mesh


def _tube(radius: float, lo: float, hi: float, axis, step: float, sections: int = 0):
    """A closed cylinder from ``lo * axis`` to ``hi * axis`` in rings at most ``step`` apart.

    TinyRenderer scans each triangle's whole screen bounding box, so one long sliver across the
    view costs as much as a filled rectangle; short rings keep every bounding box small.
    """
    n = max(1, int(np.ceil((hi - lo) / step)))
    ss = np.linspace(0.0, hi - lo, n + 1)
    profile = [(0.0, 0.0)] + [(si, radius) for si in ss] + [(hi - lo, 0.0)]
    axis = np.asarray(axis, dtype=float)
    return _revolve(profile, lo * axis, hi * axis, sections=sections or WRIST_SECTIONS)


def _axis_cylinder(axis: int, radius: float, lo: float, hi: float, center=(0, 0, 0), sections=32):
    """A cylinder along coordinate ``axis`` (0, 1, 2) from lo to hi, through ``center``."""
    p0, p1 = np.array(center, dtype=float), np.array(center, dtype=float)
    p0[axis], p1[axis] = lo, hi
    return _segment(p0, p1, radius, sections=sections)


def _slab(lo, hi) -> trimesh.Trimesh:
    """An axis-aligned box between corners lo and hi."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return _box(hi - lo, (lo + hi) / 2)


def psm_link_meshes() -> dict[str, trimesh.Trimesh]:
    """Visual meshes keyed by file stem, each in the frame of the link that carries it.

    The keys are ``<link>_<part>``; ``tools/build_assets.py`` maps them onto URDF links.
    """
    meshes: dict[str, trimesh.Trimesh] = {}
    meshes.update(_arm_meshes())
    meshes.update(_instrument_meshes())
    # The wrist fills the endoscope's view up close: no long slivers there (see the helper).
    for name, mesh in (
        ("wrist_clevis", _wrist_clevis()),
        ("wrist_link", _wrist_link()),
        ("jaw_upper", _jaw(+1.0)),
        ("jaw_lower", _jaw(-1.0)),
    ):
        meshes[name] = _split_long_edges(mesh, WRIST_MAX_EDGE)
    return meshes


def _parallelogram_pivots() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(u, h) of the parallelogram's pivots: two on the spar (b1, b2), two at the top (t1, t2)."""
    t1 = LINK_TOP_R * np.array([-np.sin(LINK_TOP_PHI), np.cos(LINK_TOP_PHI)])
    t2 = LINK_TOP_R * np.array([np.sin(LINK_TOP_PHI), np.cos(LINK_TOP_PHI)])
    foot_h = SPAR_H + SPAR_SECTION[0] / 2 + 0.008
    drop = np.array([-LINK_RUN, foot_h - t1[1]])
    return t1 + drop, t2 + drop, t1, t2


def _arm_meshes() -> dict[str, trimesh.Trimesh]:
    meshes: dict[str, trimesh.Trimesh] = {}
    # Frame 0 (remote_center): the set-up joint's end far out along the yaw axis z0: the yaw
    # drive's round housing and the set-up arm that holds it, leaving toward -x0.
    top = YAW_ARC[1] + 0.065
    meshes["base_mount"] = _union(
        [
            _revolve(
                [(0, 0), (0, 0.040), (0.006, 0.046), (0.040, 0.046), (0.046, 0.040), (0.046, 0)],
                [0, 0, top],
                [0, 0, top + 1],
            ),
            _plate(
                _stadium((0.0, top + 0.075), (-0.17, top + 0.075), 0.055), -0.035, 0.035,
                np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
            ),
            _segment([0, 0, top + 0.03], [0, 0, top + 0.075], 0.032),
        ]
    )  # fmt: skip

    # Frame 1 (yaw link): the column down the yaw axis (y1) from the set-up joint, ending in a
    # curved guide centred on the RCM: the parallelogram's top link rides it as the arm pitches
    # (the pitch turns frame 2 about z1 through the RCM), so the two stay together at any pitch.
    r0, r1, half = YAW_ARC
    guide = _plate(_arc_band(r0, r1, -half, half, n=40), -0.032, 0.032)
    end_caps = [
        _axis_cylinder(2, (r1 - r0) / 2, -0.032, 0.032, ((r0 + r1) / 2 * np.sin(s * half),
                       (r0 + r1) / 2 * np.cos(s * half), 0.0), sections=24)
        for s in (-1.0, 1.0)
    ]  # fmt: skip
    column = _revolve(
        [(0, 0), (0, 0.046), (0.012, 0.031), (top - r1 - 0.03, 0.029), (top - r1 - 0.026, 0.036),
         (top - r1 + 0.018, 0.036), (top - r1 + 0.018, 0)],
        [0, r1 - 0.018, 0], [0, 1.0, 0], sections=40,
    )  # fmt: skip
    meshes["yaw_column"] = _union([guide, *end_caps, column])

    # Frame 2 (pitch link): the insertion spar parallel to the shaft on the yaw axis's side, its
    # drive pack at the back and the cannula mount at the front, the pivots of the parallelogram,
    # then the parallelogram's two long links and its short top link.
    b1, b2, t1, t2 = _parallelogram_pivots()
    hh, ww = SPAR_SECTION
    spar = _plate(_rounded_rect(SPAR_H - hh / 2, -ww / 2, SPAR_H + hh / 2, ww / 2, 0.006), *SPAR_U)
    pack = _plate(_rounded_rect(-0.60, SPAR_H - 0.024, SPAR_U[0] + 0.01, SPAR_H + 0.040, 0.012),
                  -0.034, 0.034, _PITCH_PLANE)  # fmt: skip
    mount = _plate(_rounded_rect(SPAR_U[1] - 0.034, 0.006, SPAR_U[1], SPAR_H + hh / 2, 0.005),
                   -0.013, 0.013, _PITCH_PLANE)  # fmt: skip
    pivots = [
        _axis_cylinder(1, 0.011, -0.026, 0.026, (c[1], 0.0, c[0]), sections=28)
        for c in (b1, b2, t1, t2)
    ]
    meshes["pitch_rail"] = _union([spar, pack, mount, *pivots])
    links = [
        _plate(_stadium(b, t, 0.026), -0.017, 0.017, _PITCH_PLANE) for b, t in ((b1, t1), (b2, t2))
    ]
    top_link = _plate(_arc_band(LINK_TOP_R - 0.014, r0 - 0.002, -LINK_TOP_PHI - 0.08,
                                LINK_TOP_PHI + 0.08, n=24), -0.024, 0.024, _PITCH_PLANE)  # fmt: skip
    meshes["pitch_arms"] = _union([*links, top_link])
    # The cannula, held by the spar's mount: a tube through the RCM with a bowl at its top.
    meshes["pitch_cannula"] = _revolve(
        [(0, 0), (0, 0.0105), (0.022, 0.0105), (0.032, 0.0062), (0.092, 0.0058), (0.094, 0)],
        [0, 0, SPAR_U[1] - 0.022],
        [0, 0, 1.0],
        sections=32,
    )
    return meshes


def _instrument_meshes() -> dict[str, trimesh.Trimesh]:
    meshes: dict[str, trimesh.Trimesh] = {}
    # Frame 3 (insertion): the black shaft back from the wrist to the instrument's housing.
    meshes["instrument_shaft"] = _tube(SHAFT_RADIUS, -SHAFT_LENGTH, SHAFT_END, [0, 0, 1.0], 0.02)
    # The housing ("backend"): a rounded box under the spar's carriage, with a tapered nose where
    # the shaft leaves it; x3 points to the spar.
    back, front = -SHAFT_LENGTH - 0.088, -SHAFT_LENGTH
    x_lo, x_hi = -0.017, SPAR_H - SPAR_SECTION[0] / 2 - 0.016
    body = _plate(_rounded_rect(back, x_lo, front, x_hi, 0.008), -0.029, 0.029, _PITCH_PLANE)
    nose = _revolve(
        [(0, 0), (0, 0.011), (0.006, 0.011), (0.018, 0.0052), (0.024, 0.0050), (0.024, 0)],
        [0, 0, front - 0.002],
        [0, 0, 1.0],
    )
    meshes["instrument_housing"] = _union([body, nose])
    # The sterile adapter on the spar's carriage, and the four input discs on the housing's side.
    adapter = _plate(_rounded_rect(back - 0.008, x_hi, front + 0.006, x_hi + 0.016, 0.003),
                     -0.033, 0.033, _PITCH_PLANE)  # fmt: skip
    discs = []
    for zc in (back + 0.022, back + 0.058):
        for xc in (-0.007, 0.011):
            discs.append(_axis_cylinder(1, 0.0075, 0.028, 0.0315, (xc, 0, zc), sections=28))
            discs.append(
                _axis_cylinder(1, 0.0022, 0.0315, 0.0330, (xc + 0.004, 0, zc), sections=12)
            )
    meshes["instrument_adapter"] = _union([adapter, *discs])
    return meshes


def _wrist_clevis() -> trimesh.Trimesh:
    """Frame 4 (roll): the clevis at the shaft's end carrying the wrist-pitch pin (z4).

    The shaft comes in along -y4; two lugs, rounded about the pin, flank a slot |z4| < PITCH_SLOT
    in which the wrist link's tongue turns.
    """
    body = _tube(CLEVIS_RADIUS, SHAFT_END, END_RADIUS + 0.0002, [0, 1.0, 0], 0.001)
    rounding = _solid(
        "union",
        [
            _axis_cylinder(2, END_RADIUS, -0.01, 0.01, sections=WRIST_SECTIONS),
            _slab([-0.01, -0.02, -0.01], [0.01, 0.0, 0.01]),
        ],
    )
    slot = _slab([-0.01, -CLEARANCE, -PITCH_SLOT], [0.01, 0.01, PITCH_SLOT])
    groove = _revolve(
        [(0, 0), (0, 0.0050), (0.0006, 0.0050), (0.0006, 0)],
        [0, -0.0042, 0], [0, 0, 0], sections=WRIST_SECTIONS,
    )  # fmt: skip
    clevis = _solid("difference", [_solid("intersection", [body, rounding]), slot, groove])
    ring = _axis_cylinder(1, CLEVIS_RADIUS - 0.0003, -0.0043, -0.0036, sections=WRIST_SECTIONS)
    pin = _axis_cylinder(
        2, PIN_RADIUS, -CLEVIS_RADIUS - 0.00012, CLEVIS_RADIUS + 0.00012, sections=20
    )
    return _union([clevis, ring, pin])


def _wrist_link() -> trimesh.Trimesh:
    """Frame 5 (wrist pitch): from the pitch pin at o4 = (-A5, 0, 0) (along y5) to the jaw pin
    (z5) at the origin: a tongue in the roll clevis's slot, a round body, a distal clevis."""
    body = _tube(WRIST_RADIUS, -A5 - END_RADIUS - 0.001, END_RADIUS + 0.001, [1.0, 0, 0], 0.001)
    prox = _solid(
        "union",
        [
            _axis_cylinder(1, END_RADIUS, -0.01, 0.01, (-A5, 0, 0), sections=WRIST_SECTIONS),
            _slab([-A5, -0.01, -0.01], [0.02, 0.01, 0.01]),
        ],
    )
    dist = _solid(
        "union",
        [
            _axis_cylinder(2, END_RADIUS, -0.01, 0.01, sections=WRIST_SECTIONS),
            _slab([-0.03, -0.01, -0.01], [0.0, 0.01, 0.01]),
        ],
    )
    cuts = [
        _slab([-A5 - 0.01, PITCH_SLOT - 0.0001, -0.01], [-A5 + CLEARANCE, 0.01, 0.01]),
        _slab([-A5 - 0.01, -0.01, -0.01], [-A5 + CLEARANCE, -PITCH_SLOT + 0.0001, 0.01]),
        _slab([-CLEARANCE, -0.01, -JAW_SLOT], [0.01, 0.01, JAW_SLOT]),
    ]
    link = _solid("difference", [_solid("intersection", [body, prox, dist]), *cuts])
    pin = _axis_cylinder(
        2, PIN_RADIUS, -WRIST_RADIUS - 0.00012, WRIST_RADIUS + 0.00012, sections=20
    )
    return _union([link, pin])


def _jaw(side: float) -> trimesh.Trimesh:
    """One jaw in its own frame: pivot at the origin, tip at (a6, 0, 0), closing face at z = 0.

    ``side`` +1 builds the upper jaw (z > 0), -1 the lower one. Near the pin each jaw is a thin
    tang on its own half of the slot (the two share the pin side by side); past the wrist's lugs
    it widens into a tapered, domed jaw whose face carries transverse serrations, offset half a
    tooth between the two jaws so that they interleave.
    """
    from shapely.geometry import Polygon

    g = JAW_GAP
    root, tip = CLEARANCE, A6
    # Side profile (x, z) of the upper jaw: serrated face, back sloping down to the tip.
    pitch, depth = 0.00050, 0.00014
    x_teeth = np.arange(root + 0.0002 + (0.0 if side > 0 else pitch / 2), tip - 0.0005, pitch)
    face = [(0.0, g)]
    for x in x_teeth:
        face += [(x, g), (x + pitch / 2, g + depth)]
    face += [(tip - 0.0002, g)]
    xs = np.linspace(0.0, 1.0, 9)
    back = [(tip - (tip - root) * s, g + 0.0005 + (0.0021 - 0.0005) * s**0.8) for s in xs]
    profile = Polygon(face + [(tip, g + 0.00018)] + back + [(-0.0030, 0.0024), (-0.0030, g)])
    side_cut = _plate(profile, -0.003, 0.003, np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]))
    # Plan (x, y): the tang on this jaw's half of the slot, then the tapered blade.
    half = JAW_SLOT - 0.00005
    y_in, y_out = (0.00004, half) if side > 0 else (-half, -0.00004)
    tang = _slab([-0.0032, y_in, -0.004], [root + 0.0003, y_out, 0.004])
    ts = np.linspace(0.0, 1.0, 8)
    w = 0.00150 - 0.00068 * ts**1.2
    outline = [(root + (tip - root - 0.0004) * t, wi) for t, wi in zip(ts, w, strict=True)]
    tip_arc = [
        (tip - 0.0004 + 0.0004 * np.cos(a), 0.0009 * np.sin(a))
        for a in np.linspace(np.pi / 2, -np.pi / 2, 7)
    ]
    outline = outline[:-1] + [(x, y) for x, y in tip_arc] + [(x, -y) for x, y in outline[-2::-1]]
    blade = _plate(
        Polygon([(root - 0.0006, outline[0][1])] + outline + [(root - 0.0006, -outline[0][1])]),
        -0.004,
        0.004,
    )
    plan = _solid("union", [tang, blade])
    # The back is domed across the blade: inside a cone about the face line.
    dome = _revolve([(0, 0), (0, 0.0026), (tip - root + 0.002, 0.0011), (tip - root + 0.002, 0)],
                    [root - 0.001, 0, g], [1.0, 0, g], sections=WRIST_SECTIONS)  # fmt: skip
    dome = _solid("union", [dome, _slab([-0.004, -0.004, -0.004], [root, 0.004, 0.004])])
    jaw = _solid("intersection", [side_cut, plan, dome])
    hub = _axis_cylinder(1, 0.0024, y_in, y_out, sections=32)
    jaw = _solid("union", [jaw, hub])
    if side < 0:  # mirror through the face plane z = 0
        jaw.apply_transform(np.diag([1.0, 1.0, -1.0, 1.0]))
        jaw.invert()
    jaw.fix_normals()
    return jaw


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
