"""Writes the PSM's URDF and meshes into assets/ from Table I and app.meshes.

Run ``python tools/build_assets.py`` after changing the DH table or a mesh; the outputs are
committed so that a user never needs this script. Each DH joint becomes a URDF joint whose origin
holds the table's constant theta offset, followed by a fixed joint that holds the row's
``Tz(d) Tx(a) Rx(alpha)``: so the link named after each DH frame is exactly that frame, and the
chain from ``remote_center`` to ``tool_tip`` equals ``app.ik.forward``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app import ik  # noqa: E402
from app.meshes import SHAFT_RADIUS, psm_link_meshes  # noqa: E402

DH_LINKS = (
    "yaw_link",
    "pitch_link",
    "insertion_link",
    "roll_link",
    "wrist_pitch_link",
    "wrist_yaw_link",
)
# Which meshes each link carries, with an RGBA colour.
WHITE, GREY, DARK, STEEL, BLUE = (
    (0.88, 0.89, 0.90, 1.0),
    (0.55, 0.57, 0.60, 1.0),
    (0.12, 0.12, 0.14, 1.0),
    (0.74, 0.76, 0.80, 1.0),
    (0.20, 0.38, 0.62, 1.0),
)
VISUALS = {
    "remote_center": [("base_mount", GREY)],
    "yaw_link": [("yaw_column", WHITE)],
    "pitch_link": [("pitch_rail", GREY), ("pitch_arms", WHITE), ("pitch_cannula", BLUE)],
    "insertion_link": [
        ("instrument_shaft", DARK),
        ("instrument_housing", WHITE),
        ("instrument_adapter", GREY),
    ],
    "roll_link": [("wrist_clevis", STEEL)],
    "wrist_pitch_link": [("wrist_link", STEEL)],
    "jaw_1_link": [("jaw_upper", STEEL)],
    "jaw_2_link": [("jaw_lower", STEEL)],
}
# Simple collision shapes (pybullet needs some): (link, kind, size, xyz, rpy).
COLLISIONS = {
    "insertion_link": ("cylinder", (SHAFT_RADIUS, 0.40), (0, 0, -0.20), (0, 0, 0)),
    "roll_link": ("sphere", (0.0042,), (0, 0, 0), (0, 0, 0)),
    "wrist_pitch_link": ("box", (ik.A5, 0.0036, 0.003), (-ik.A5 / 2, 0, 0), (0, 0, 0)),
    "jaw_1_link": ("box", (ik.A6, 0.0025, 0.001), (ik.A6 / 2, 0, 0.0006), (0, 0, 0)),
    "jaw_2_link": ("box", (ik.A6, 0.0025, 0.001), (ik.A6 / 2, 0, -0.0006), (0, 0, 0)),
}
JAW_LIMIT = (0.0, 0.8)  # rad, each jaw's opening


def _fmt(values) -> str:
    return " ".join(f"{v:.17g}" for v in values)


def _origin(parent: ET.Element, T: np.ndarray) -> None:
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")  # URDF rpy: fixed-axis x, y, z
    ET.SubElement(parent, "origin", xyz=_fmt(T[:3, 3]), rpy=_fmt(rpy))


def _link(robot: ET.Element, name: str, mass: float = 0.01) -> ET.Element:
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=f"{mass}")
    i = 1e-6
    ET.SubElement(
        inertial, "inertia", ixx=f"{i}", iyy=f"{i}", izz=f"{i}", ixy="0", ixz="0", iyz="0"
    )
    for stem, rgba in VISUALS.get(name, []):
        visual = ET.SubElement(link, "visual", name=stem)
        ET.SubElement(visual, "origin", xyz="0 0 0", rpy="0 0 0")
        geometry = ET.SubElement(visual, "geometry")
        ET.SubElement(geometry, "mesh", filename=f"../meshes/{stem}.stl")
        material = ET.SubElement(visual, "material", name=f"{stem}_color")
        ET.SubElement(material, "color", rgba=_fmt(rgba))
    if name in COLLISIONS:
        kind, size, xyz, rpy = COLLISIONS[name]
        collision = ET.SubElement(link, "collision")
        ET.SubElement(collision, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
        geometry = ET.SubElement(collision, "geometry")
        if kind == "cylinder":
            ET.SubElement(geometry, "cylinder", radius=f"{size[0]}", length=f"{size[1]}")
        elif kind == "sphere":
            ET.SubElement(geometry, "sphere", radius=f"{size[0]}")
        else:
            ET.SubElement(geometry, "box", size=_fmt(size))
    return link


def _joint(robot, name, kind, parent, child, T, axis=(0, 0, 1), limit=None, velocity=1.0):
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    _origin(joint, T)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    if kind != "fixed":
        ET.SubElement(joint, "axis", xyz=_fmt(axis))
        lo, hi = limit
        ET.SubElement(
            joint,
            "limit",
            lower=f"{lo:.17g}",
            upper=f"{hi:.17g}",
            effort="10",
            velocity=f"{velocity}",
        )
    return joint


def _Rz(theta: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]
    return T


def _constant_part(d: float, a: float, alpha: float) -> np.ndarray:
    """Tz(d) Tx(a) Rx(alpha) of one DH row."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([alpha, 0, 0]).as_matrix()
    T[:3, 3] = [a, 0, d]
    return T


def build_urdf() -> str:
    robot = ET.Element("robot", name="psm")
    _link(robot, "remote_center", mass=1.0)
    parent = "remote_center"
    for i, (name, child) in enumerate(zip(ik.JOINT_NAMES, DH_LINKS, strict=True)):
        theta0, d, a, alpha = ik.DH[i]
        moving = f"{name}_frame"
        _link(robot, moving)
        kind = "prismatic" if ik.PRISMATIC[i] else "revolute"
        lo, hi = ik.JOINT_LIMITS[i]
        velocity = ik.JOINT_SPEED_LIMITS[i]
        _joint(robot, name, kind, parent, moving, _Rz(theta0), limit=(lo, hi), velocity=velocity)
        _link(robot, child)
        _joint(robot, f"{child}_fixed", "fixed", moving, child, _constant_part(d, a, alpha))
        parent = child
    T_6_tip = np.eye(4)
    T_6_tip[:3, :3] = ik.R_6_TIP
    _link(robot, "tool_tip", mass=0.001)
    _joint(robot, "tool_tip_fixed", "fixed", parent, "tool_tip", T_6_tip)
    # The jaws pivot on the jaw axis z5 = y6, a6 behind the tip, and open away from each other.
    pivot = np.eye(4)
    pivot[0, 3] = -ik.A6
    for j, axis in ((1, (0, -1, 0)), (2, (0, 1, 0))):
        _link(robot, f"jaw_{j}_link", mass=0.001)
        _joint(robot, f"jaw_{j}", "revolute", parent, f"jaw_{j}_link", pivot, axis, JAW_LIMIT)
    ET.indent(robot)
    header = (
        '<?xml version="1.0"?>\n'
        "<!-- Generated by tools/build_assets.py from Table I of the paper; do not edit. -->\n"
    )
    return header + ET.tostring(robot, encoding="unicode") + "\n"


def main() -> None:
    meshes_dir = ROOT / "assets" / "meshes"
    urdf_dir = ROOT / "assets" / "urdf"
    meshes_dir.mkdir(parents=True, exist_ok=True)
    urdf_dir.mkdir(parents=True, exist_ok=True)
    for stem, mesh in psm_link_meshes().items():
        mesh.export(meshes_dir / f"{stem}.stl")
    (urdf_dir / "psm.urdf").write_text(build_urdf())
    print(f"wrote {urdf_dir / 'psm.urdf'} and {len(psm_link_meshes())} meshes in {meshes_dir}")


if __name__ == "__main__":
    main()
