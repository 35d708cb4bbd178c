"""Circular needle-drive planning: the exit-point map, the drive trajectory, a background worker.

Everything is in the left-camera optical frame ``cam``, in metres and radians. The tissue is
locally the plane through the entry point with unit normal ``n`` pointing toward the camera.
For a yaw ``psi`` about ``n`` the needle plane is perpendicular to the tissue and contains the
direction ``u(psi)``; the needle axis ``u x n`` lies in the tissue plane, and the centre sits at
height ``h = height_fraction * radius`` above the midpoint of entry and exit, so that
``exit = entry + 2 sqrt(r^2 - h^2) u``. The drive is a pure rotation of the needle about its
fixed axis: the tip starts at the entry, passes exactly through the exit and goes on by the
emergence length so the other arm can take it.

The needle frame has its origin at the needle centre and z along the needle axis; the tip is at
``r x`` and the body trails over the angles [-pi, 0]. A drive rotates it about +z.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from app import ik

# ---------------------------------------------------------------------------------------------
# Needle


MAX_RADIUS = 0.05  # m: far beyond any suture needle; a larger value is a unit mistake


@dataclass(frozen=True)
class NeedleSpec:
    """A circular needle, how it is driven, and how the gripper holds it.

    The grasp: the needle wire passes between the jaws ``grasp_depth`` behind the tip,
    perpendicular to them, at ``grasp_angle`` (rad along the arc) back from the needle tip, near
    the suture end as in the paper's Fig. 4. With zero ``grasp_tilt`` (about the wire) and
    ``grasp_skew`` (about the jaws' closing direction) the needle axis is parallel to the jaws.
    ``tangent_sign`` says whether the needle tip points along +x_tip or -x_tip from the grasp,
    ``axis_sign`` whether the needle axis is along +z_tip or -z_tip.

    The grasp defaults came from ``tools/search_defaults.py``, which sweeps the grasp and the
    default scene's portals with the batched IK and keeps the setting whose exit maps are both
    rich and informative for entries across the task region (see that script's docstring). With
    the needle axis along the jaws (tilt 0) no portal 45-75 degrees above the tissue gave a
    viable exit: the wrist cannot turn the needle through its 150-degree drive. Tilted 45
    degrees about the wire and skewed 20 degrees in the jaws, about 30% of exits are viable.
    """

    radius: float = 0.012
    height_fraction: float = 0.6
    emergence: float = 0.008
    grasp_angle: float = math.radians(155.0)
    grasp_depth: float = 0.003
    grasp_tilt: float = math.radians(45.0)
    grasp_skew: float = math.radians(20.0)
    tangent_sign: int = 1
    axis_sign: int = -1

    def __post_init__(self) -> None:
        for name in ("radius", "height_fraction", "emergence", "grasp_angle", "grasp_depth"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"needle {name} should be a finite number but got {value!r}")
        for name in ("grasp_tilt", "grasp_skew"):
            value = getattr(self, name)
            if not math.isfinite(value) or abs(value) > math.pi / 2:
                raise ValueError(f"needle {name} should be within [-pi/2, pi/2] but got {value}")
        if not 0 < self.radius <= MAX_RADIUS:
            raise ValueError(
                f"needle radius should be in (0, {MAX_RADIUS}] m but got {self.radius}"
            )
        if not 0 < self.height_fraction < 1:
            raise ValueError(
                f"needle height fraction should be in (0, 1) but got {self.height_fraction}"
            )
        if self.emergence < 0:
            raise ValueError(f"needle emergence should be >= 0 m but got {self.emergence}")
        if not 0 < self.grasp_angle <= math.pi:
            raise ValueError(
                f"needle grasp angle should be in (0, pi] rad but got {self.grasp_angle}"
            )
        if not 0 <= self.grasp_depth <= ik.A6:
            raise ValueError(
                f"grasp depth should be within the jaws, [0, {ik.A6}] m, but got {self.grasp_depth}"
            )
        if self.tangent_sign not in (-1, 1) or self.axis_sign not in (-1, 1):
            raise ValueError(
                f"tangent_sign and axis_sign should be +1 or -1 but got "
                f"{self.tangent_sign}, {self.axis_sign}"
            )

    @property
    def height(self) -> float:
        """Needle-centre height above the tissue plane, m."""
        return self.height_fraction * self.radius

    @property
    def half_chord(self) -> float:
        """Half the entry-exit distance, m."""
        return math.sqrt(self.radius**2 - self.height**2)

    @property
    def bite(self) -> float:
        """Entry-to-exit distance, m."""
        return 2.0 * self.half_chord

    @property
    def theta_exit(self) -> float:
        """Needle rotation from entry to exit, rad: the arc under the tissue."""
        return 2.0 * math.atan2(self.half_chord, self.height)

    @property
    def theta_end(self) -> float:
        """Needle rotation at the end of the drive, rad: the exit plus the emergence."""
        return self.theta_exit + self.emergence / self.radius

    @property
    def T_tip_needle(self) -> np.ndarray:
        """The grasp: the needle frame in the gripper-tip frame, (4, 4)."""
        grasp = np.array([0.0, 0.0, -self.grasp_depth])
        c, s = math.cos(self.grasp_tilt), math.sin(self.grasp_tilt)
        Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        c, s = math.cos(self.grasp_skew), math.sin(self.grasp_skew)
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        R_g = Ry @ Rx
        tangent = R_g @ np.array([self.tangent_sign, 0.0, 0.0])
        axis = R_g @ np.array([0.0, 0.0, self.axis_sign])
        radial = np.cross(tangent, axis)
        # The same three directions in the needle frame, at the grasp (phi = -grasp_angle).
        b = self.grasp_angle
        radial_n = np.array([math.cos(b), -math.sin(b), 0.0])
        tangent_n = np.array([math.sin(b), math.cos(b), 0.0])
        R = (
            np.column_stack([radial, tangent, axis])
            @ np.column_stack([radial_n, tangent_n, [0.0, 0.0, 1.0]]).T
        )
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = grasp - self.radius * radial
        return T

    @property
    def T_needle_tip(self) -> np.ndarray:
        """The gripper-tip frame in the needle frame, (4, 4)."""
        return _inv(self.T_tip_needle)


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


# ---------------------------------------------------------------------------------------------
# Geometry


def _check_point(name: str, value: Any) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"{name} should be a vector of shape (3,) but got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} should be finite but got {v.tolist()}")
    return v


def _check_normal(value: Any) -> np.ndarray:
    n = _check_point("normal", value)
    norm = np.linalg.norm(n)
    if norm < 1e-9:
        raise ValueError(f"normal should be a non-zero vector but got {n.tolist()}")
    return n / norm


def _check_transform(name: str, value: Any) -> np.ndarray:
    T = np.asarray(value, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} should be a 4x4 transform but got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} should be finite")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} should hold a proper rotation")
    return T


def tissue_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t1, t2) of the tissue plane; yaw 0 is t1, yaw pi/2 is t2 = n x t1.

    t1 is the camera's x axis projected onto the plane, so yaw 0 points to the image's right.
    """
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = ref - normal * (ref @ normal)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(normal, t1)


def drive_angles(needle: NeedleSpec, n_arc: int) -> np.ndarray:
    """Needle rotations sampled along a drive, (M,): 0 (entry) .. theta_end, with theta_exit."""
    if n_arc < 2:
        raise ValueError(f"n_arc should be >= 2 but got {n_arc}")
    thetas = np.linspace(0.0, needle.theta_end, n_arc)
    return np.unique(np.append(thetas, needle.theta_exit))


def needle_frames(
    entry: np.ndarray, normal: np.ndarray, yaw: np.ndarray, thetas: np.ndarray, needle: NeedleSpec
) -> np.ndarray:
    """Needle poses along drives: yaw (K,), thetas (M,) -> Ts_cam_needle (K, M, 4, 4)."""
    t1, t2 = tissue_basis(normal)
    u = np.cos(yaw)[:, None] * t1 + np.sin(yaw)[:, None] * t2  # (K, 3) entry -> exit
    axis = np.cross(u, normal)  # (K, 3), unit since u is normal to n
    center = entry + needle.half_chord * u + needle.height * normal  # (K, 3)
    x0 = (entry - center) / needle.radius  # the tip direction at the start
    y0 = np.cross(axis, x0)
    c, s = np.cos(thetas)[None, :, None], np.sin(thetas)[None, :, None]
    # Rotating about the axis keeps it fixed and turns (x0, y0) in their plane.
    x = c * x0[:, None, :] + s * y0[:, None, :]
    y = -s * x0[:, None, :] + c * y0[:, None, :]
    K, M = len(yaw), len(thetas)
    T = np.zeros((K, M, 4, 4))
    T[..., :3, 0] = x
    T[..., :3, 1] = y
    T[..., :3, 2] = axis[:, None, :]
    T[..., :3, 3] = center[:, None, :]
    T[..., 3, 3] = 1.0
    return T


def exit_points(entry: np.ndarray, normal: np.ndarray, yaw: np.ndarray, needle: NeedleSpec):
    """Exits for yaws (K,) -> (K, 3): on the circle of radius ``needle.bite`` about the entry."""
    t1, t2 = tissue_basis(normal)
    u = np.cos(yaw)[:, None] * t1 + np.sin(yaw)[:, None] * t2
    return entry + needle.bite * u


# ---------------------------------------------------------------------------------------------
# Feasibility of batches of drives


@dataclass(frozen=True)
class _DriveCheck:
    q: np.ndarray  # (A, K, M, 6)
    ok_ik: np.ndarray  # (A, K, M)
    clear: np.ndarray  # (A, K, M): jaws on the camera side of the tissue
    margin: np.ndarray  # (A, K, M): worst normalised joint margin at each sample

    @property
    def ok(self) -> np.ndarray:
        return self.ok_ik & self.clear


def _check_drives(
    Ts_cam_needle: np.ndarray,
    Ts_cam_rcm: np.ndarray,
    needle: NeedleSpec,
    entry: np.ndarray,
    normal: np.ndarray,
    clearance: float,
) -> _DriveCheck:
    """IK and tissue clearance of needle poses (K, M, 4, 4) for arms (A, 4, 4) in one IK call."""
    Ts_cam_tip = Ts_cam_needle @ needle.T_needle_tip  # (K, M, 4, 4)
    Ts_rcm_tip = _inv(Ts_cam_rcm)[:, None, None] @ Ts_cam_tip[None]  # (A, K, M, 4, 4)
    q, ok = ik.inverse(Ts_rcm_tip)
    # Both ends of the jaws, the tip and the pivot o5, must stay above the tissue plane.
    tip = Ts_cam_tip[..., :3, 3]
    pivot = tip - ik.A6 * Ts_cam_tip[..., :3, 2]
    height = np.minimum((tip - entry) @ normal, (pivot - entry) @ normal)
    clear = np.broadcast_to(height >= clearance, ok.shape)
    with np.errstate(invalid="ignore"):
        margin = np.nan_to_num(ik.limit_margin(q).min(axis=-1), nan=-1.0)
    return _DriveCheck(q=q, ok_ik=ok, clear=clear, margin=margin)


# ---------------------------------------------------------------------------------------------
# The exit-point map


@dataclass(frozen=True)
class ExitMap:
    """Candidate exits for one entry: ``exit_points`` (K, 3), ``yaw`` (K,), ``viable`` (K,),
    ``score`` (K,) in [0, 1] where viable (the worst joint-limit margin along the drive: 0
    touches a limit, 1 is mid-range; 0 where not viable), ``arm`` (K,) the best arm's name or
    None per exit, and ``per_arm`` the viability and score of each arm."""

    entry: np.ndarray
    normal: np.ndarray
    needle: NeedleSpec
    exit_points: np.ndarray
    yaw: np.ndarray
    viable: np.ndarray
    score: np.ndarray
    arm: tuple[str | None, ...]
    per_arm: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    ms: float = 0.0

    def counts(self) -> dict[str, int]:
        """Viable exits per arm (an exit may be viable for several)."""
        return {name: int(v.sum()) for name, (v, _) in self.per_arm.items()}

    def to_json(self) -> dict:
        return {
            "entry": self.entry.tolist(),
            "normal": self.normal.tolist(),
            "radius": self.needle.radius,
            "height_fraction": self.needle.height_fraction,
            "ms": self.ms,
            "counts": self.counts(),
            "exits": [
                {
                    "point": p.tolist(),
                    "viable": bool(v),
                    "arm": a,
                    "score": float(s),
                    "yaw": float(y),
                }
                for p, v, a, s, y in zip(
                    self.exit_points, self.viable, self.arm, self.score, self.yaw, strict=True
                )
            ],
        }


def plan_exit_map(
    entry: Any,
    normal: Any,
    arms: Mapping[str, np.ndarray],
    needle: NeedleSpec | None = None,
    *,
    n_yaw: int = 72,
    n_arc: int = 100,
    clearance: float = 0.0005,
) -> ExitMap:
    """The exit-point map of an entry for every arm in ``arms`` (name -> T_cam_rcm).

    Each exit's best arm is the viable arm with the highest score. Every yaw's drive is sampled
    at ``n_arc`` needle rotations plus the exact exit instant, and all must pass: IK within the
    joint limits and both jaw ends at least ``clearance`` m above the tissue plane. All arms,
    yaws and samples go through one batched IK call.
    """
    t0 = time.perf_counter()
    needle = NeedleSpec() if needle is None else needle
    entry = _check_point("entry", entry)
    normal = _check_normal(normal)
    if not isinstance(n_yaw, int | np.integer) or n_yaw < 1:
        raise ValueError(f"n_yaw should be a positive integer but got {n_yaw!r}")
    if not arms:
        raise ValueError("at least one arm (name -> T_cam_rcm) is needed")
    names = list(arms)
    Ts_cam_rcm = np.stack([_check_transform(f"T_cam_rcm of {n}", arms[n]) for n in names])
    yaw = np.linspace(0.0, 2 * np.pi, int(n_yaw), endpoint=False)
    thetas = drive_angles(needle, n_arc)
    Ts = needle_frames(entry, normal, yaw, thetas, needle)
    check = _check_drives(Ts, Ts_cam_rcm, needle, entry, normal, clearance)
    viable_arm = check.ok.all(axis=-1)  # (A, K)
    score_arm = np.where(viable_arm, np.clip(check.margin.min(axis=-1), 0.0, 1.0), 0.0)
    best = np.argmax(np.where(viable_arm, score_arm, -1.0), axis=0)  # (K,)
    viable = viable_arm.any(axis=0)
    score = np.where(viable, score_arm[best, np.arange(len(yaw))], 0.0)
    arm = tuple(names[b] if v else None for b, v in zip(best, viable, strict=True))
    return ExitMap(
        entry=entry,
        normal=normal,
        needle=needle,
        exit_points=exit_points(entry, normal, yaw, needle),
        yaw=yaw,
        viable=viable,
        score=score,
        arm=arm,
        per_arm={n: (viable_arm[i], score_arm[i]) for i, n in enumerate(names)},
        ms=(time.perf_counter() - t0) * 1e3,
    )


def plan_exit_points(
    entry: Any,
    normal: Any,
    T_cam_rcm: np.ndarray,
    needle: NeedleSpec | None = None,
    *,
    n_yaw: int = 72,
    n_arc: int = 100,
    clearance: float = 0.0005,
) -> ExitMap:
    """The exit-point map of one arm: see ``plan_exit_map``."""
    return plan_exit_map(
        entry, normal, {"arm": T_cam_rcm}, needle, n_yaw=n_yaw, n_arc=n_arc, clearance=clearance
    )


# ---------------------------------------------------------------------------------------------
# The drive


@dataclass(frozen=True)
class DrivePlan:
    """A time-stamped needle drive, or why there is none, for the tissue ``normal`` it names.

    ``t`` (N,) s increasing from 0; ``q`` (N, 6) within limits; ``Ts_cam_tip`` (N, 4, 4);
    ``Ts_cam_needle`` (N, 4, 4); ``needle_tip`` (N, 3) in the camera frame; ``phase`` (N,) 0 on
    the approach, 1 during the drive. ``i_entry`` and ``i_exit`` index the samples at which the
    tip is exactly at the entry and at the exit. Where ``ok`` is False every array is empty and
    ``reason`` says which joint or constraint failed and where on the arc.
    """

    ok: bool
    reason: str
    arm: str
    entry: np.ndarray
    exit_point: np.ndarray
    normal: np.ndarray
    needle: NeedleSpec
    t: np.ndarray
    q: np.ndarray
    Ts_cam_tip: np.ndarray
    Ts_cam_needle: np.ndarray
    needle_tip: np.ndarray
    phase: np.ndarray
    i_entry: int = -1
    i_exit: int = -1
    score: float = 0.0

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0


def _empty_plan(reason, arm, entry, exit_point, normal, needle) -> DrivePlan:
    z = np.zeros((0,))
    return DrivePlan(
        ok=False,
        reason=reason,
        arm=arm,
        entry=entry,
        exit_point=exit_point,
        normal=normal,
        needle=needle,
        t=z,
        q=np.zeros((0, 6)),
        Ts_cam_tip=np.zeros((0, 4, 4)),
        Ts_cam_needle=np.zeros((0, 4, 4)),
        needle_tip=np.zeros((0, 3)),
        phase=np.zeros((0,), dtype=int),
    )


def _segment_times(q: np.ndarray, tip: np.ndarray, tip_speed: float) -> np.ndarray:
    """Durations (N-1,) between samples so no joint and not the needle tip exceeds its speed."""
    dq = np.abs(np.diff(q, axis=0)) / ik.JOINT_SPEED_LIMITS
    dtip = np.linalg.norm(np.diff(tip, axis=0), axis=-1) / tip_speed
    return np.maximum(np.maximum(dq.max(axis=-1), dtip), 1e-4)  # strictly increasing time


def plan_drive(
    entry: Any,
    exit_point: Any,
    normal: Any,
    T_cam_rcm: np.ndarray,
    needle: NeedleSpec | None = None,
    *,
    arm: str = "arm",
    q_start: Any | None = None,
    n_arc: int = 100,
    clearance: float = 0.0005,
    tip_speed: float = 0.004,
    approach_speed: float = 0.015,
    exit_tolerance: float = 0.0005,
) -> DrivePlan:
    """Plans the drive from ``entry`` to ``exit_point`` for one arm (T_cam_rcm).

    The exit must lie on the reachable circle (within ``exit_tolerance`` m of ``needle.bite``
    from the entry, in the tissue plane); the drive then passes exactly through the point of the
    circle in its direction, which ``DrivePlan.exit_point`` records. The arc is sampled as in the
    exit map (``n_arc`` rotations plus the exit instant), so a viable marker's drive passes the
    same checks. The needle tip moves at most ``tip_speed`` m/s and no joint beyond
    ``ik.JOINT_SPEED_LIMITS``. With ``q_start`` (6,), an approach that keeps clear of the tissue
    (see ``_approach``) leads to the drive's first pose. An infeasible request returns
    ``ok=False`` with the reason and no trajectory.
    """
    needle = NeedleSpec() if needle is None else needle
    entry = _check_point("entry", entry)
    exit_point = _check_point("exit point", exit_point)
    normal = _check_normal(normal)
    T_cam_rcm = _check_transform("T_cam_rcm", T_cam_rcm)
    if not (math.isfinite(tip_speed) and tip_speed > 0):
        raise ValueError(f"tip_speed should be > 0 m/s but got {tip_speed}")
    chord = exit_point - entry
    off_plane = chord @ normal
    in_plane = chord - off_plane * normal
    dist = float(np.linalg.norm(in_plane))
    if abs(dist - needle.bite) > exit_tolerance or abs(off_plane) > exit_tolerance:
        return _empty_plan(
            f"the exit must lie {needle.bite * 1e3:.1f} mm from the entry in the tissue plane "
            f"for this needle; it is {dist * 1e3:.1f} mm away and {off_plane * 1e3:.1f} mm off "
            "the plane",
            arm,
            entry,
            exit_point,
            normal,
            needle,
        )
    t1, t2 = tissue_basis(normal)
    yaw = math.atan2(in_plane @ t2, in_plane @ t1)
    exit_point = exit_points(entry, normal, np.array([yaw]), needle)[0]
    thetas = drive_angles(needle, n_arc)
    Ts_needle = needle_frames(entry, normal, np.array([yaw]), thetas, needle)
    check = _check_drives(Ts_needle, T_cam_rcm[None], needle, entry, normal, clearance)
    ok = check.ok[0, 0]
    if not ok.all():
        i = int(np.argmin(ok))
        where = (
            f"at {np.degrees(thetas[i]):.0f} deg of the {np.degrees(thetas[-1]):.0f} deg drive "
            f"({'before' if thetas[i] <= needle.theta_exit else 'after'} the exit)"
        )
        if not check.ok_ik[0, 0, i]:
            why = ", ".join(ik.violated_joints(check.q[0, 0, i]))
            reason = f"{arm}: joint limit {where}: {why}"
        else:
            reason = f"{arm}: the jaws would touch the tissue {where}"
        return _empty_plan(reason, arm, entry, exit_point, normal, needle)

    q_drive = check.q[0, 0]
    Ts_needle = Ts_needle[0]
    Ts_tip = Ts_needle @ needle.T_needle_tip
    tips = Ts_needle[:, :3, 3] + needle.radius * Ts_needle[:, :3, 0]
    dt = _segment_times(q_drive, tips, tip_speed)
    t_drive = np.concatenate([[0.0], np.cumsum(dt)])
    i_entry = 0
    i_exit = int(np.flatnonzero(thetas == needle.theta_exit)[0])

    if q_start is not None:
        q_start = np.asarray(q_start, dtype=float)
        if q_start.shape != (6,) or not np.all(np.isfinite(q_start)):
            raise ValueError(f"q_start should be a finite (6,) vector but got {q_start!r}")
        if not ik.within_limits(q_start):
            raise ValueError(
                f"q_start is outside the joint limits: {', '.join(ik.violated_joints(q_start))}"
            )
        approach = _approach(
            q_start, Ts_tip[0], T_cam_rcm, needle, entry, normal, clearance=clearance,
            tip_speed=tip_speed, approach_speed=approach_speed,
        )  # fmt: skip
        if isinstance(approach, str):
            return _empty_plan(f"{arm}: {approach}", arm, entry, exit_point, normal, needle)
        q_app, t_app, Ts_tip_app = approach
        Ts_needle_app = Ts_tip_app @ needle.T_tip_needle
        tips_app = Ts_needle_app[:, :3, 3] + needle.radius * Ts_needle_app[:, :3, 0]
        n_app = len(q_app) - 1  # the approach's last sample is the drive's first
        t = np.concatenate([t_app[:-1], t_app[-1] + t_drive])
        q = np.concatenate([q_app[:-1], q_drive])
        Ts_tip = np.concatenate([Ts_tip_app[:-1], Ts_tip])
        Ts_needle = np.concatenate([Ts_needle_app[:-1], Ts_needle])
        tips = np.concatenate([tips_app[:-1], tips])
        phase = np.concatenate([np.zeros(n_app, dtype=int), np.ones(len(thetas), dtype=int)])
        i_entry, i_exit = i_entry + n_app, i_exit + n_app
    else:
        t, q, phase = t_drive, q_drive, np.ones(len(thetas), dtype=int)
    score = float(np.clip(check.margin[0, 0].min(), 0.0, 1.0))
    return DrivePlan(
        ok=True,
        reason="",
        arm=arm,
        entry=entry,
        exit_point=exit_point,
        normal=normal,
        needle=needle,
        t=t,
        q=q,
        Ts_cam_tip=Ts_tip,
        Ts_cam_needle=Ts_needle,
        needle_tip=tips,
        phase=phase,
        i_entry=i_entry,
        i_exit=i_exit,
        score=score,
    )


#: The approach descends onto the entry from this high above it, or from the highest of these
#: that the wrist can reach, m.
APPROACH_HEIGHTS = (0.015, 0.010, 0.008, 0.006, 0.004, 0.003, 0.002)


def _approach(
    q_start: np.ndarray,
    T_cam_tip_first: np.ndarray,
    T_cam_rcm: np.ndarray,
    needle: NeedleSpec,
    entry: np.ndarray,
    normal: np.ndarray,
    *,
    clearance: float,
    tip_speed: float,
    approach_speed: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
    """From q_start to the drive's first pose without touching the tissue: (q, t, Ts_cam_tip).

    Three legs: lift the gripper straight up along the normal until it and the needle tip are
    ``height`` above the tissue plane (if they are lower); a smooth joint-space move to the pose
    ``height`` above the drive's first pose; a straight descent onto it, the needle tip reaching
    the entry last. ``height`` is the first of APPROACH_HEIGHTS whose descent the wrist can
    follow. Every sample must keep the jaws and the needle tip above the tissue (the tip meets it
    only at the end) with its joints within limits. The lift and the move go at most
    ``approach_speed`` (needle tip, m/s), the descent at ``tip_speed``; no joint beyond its speed
    limit. A string says why there is no such approach.
    """
    T_rcm_cam = _inv(T_cam_rcm)
    needle_tip_in_tip = needle.T_tip_needle @ np.array([needle.radius, 0.0, 0.0, 1.0])

    def lifted(T: np.ndarray, heights: np.ndarray) -> np.ndarray:
        Ts = np.repeat(T[None], len(heights), axis=0)
        Ts[:, :3, 3] += heights[:, None] * normal
        return Ts

    def lowest(Ts: np.ndarray) -> np.ndarray:
        """Height above the tissue plane of the lowest of jaw tip, jaw pivot and needle tip."""
        tip = Ts[..., :3, 3]
        pivot = tip - ik.A6 * Ts[..., :3, 2]
        needle_tip = (Ts @ needle_tip_in_tip)[..., :3]
        return np.minimum.reduce([(x - entry) @ normal for x in (tip, pivot, needle_tip)])

    failure = "no approach: the wrist cannot descend onto the entry within its limits"
    for height in APPROACH_HEIGHTS:
        Ts_down = lifted(T_cam_tip_first, np.linspace(height, 0.0, 25))
        q_down, ok = ik.inverse(T_rcm_cam @ Ts_down)
        if not ok.all():
            continue
        T_cam_tip_0 = T_cam_rcm @ ik.forward(q_start)
        rise = max(0.0, height - float(lowest(T_cam_tip_0)))
        Ts_lift = lifted(T_cam_tip_0, np.linspace(0.0, rise, 12 if rise > 0 else 1))
        q_lift, ok = ik.inverse(T_rcm_cam @ Ts_lift)
        if not ok.all():
            failure = "no approach: the gripper cannot lift clear of the tissue from where it is"
            continue
        q_lift[0] = q_start
        tau = np.linspace(0.0, 1.0, 40)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        # The move: straight in joint space, or else straight in space with the orientation
        # slerped (it swings the needle differently); the first that stays clear wins.
        moves = [q_lift[-1] + s[:, None] * (q_down[0] - q_lift[-1])]
        Ts_a, Ts_b = Ts_lift[-1], Ts_down[0]
        rots = Slerp([0.0, 1.0], Rotation.from_matrix([Ts_a[:3, :3], Ts_b[:3, :3]]))(s)
        Ts_cart = np.repeat(Ts_a[None], len(s), axis=0)
        Ts_cart[:, :3, :3] = rots.as_matrix()
        Ts_cart[:, :3, 3] = Ts_a[:3, 3] + s[:, None] * (Ts_b[:3, 3] - Ts_a[:3, 3])
        q_cart, ok_cart = ik.inverse(T_rcm_cam @ Ts_cart)
        if ok_cart.all():
            q_cart[0], q_cart[-1] = q_lift[-1], q_down[0]
            moves.append(q_cart)
        found = False
        for q_move in moves:
            Ts_move = T_cam_rcm @ ik.forward(q_move)
            n_lift, n_move = len(q_lift), len(q_move) - 1
            # Leaving the tissue (the lift) and reaching the entry (the end) may touch it.
            if (lowest(Ts_move[1:]) >= min(clearance, height)).all():
                found = True
                break
        if not found:
            failure = "no approach: the gripper or the needle would touch the tissue on the way"
            continue
        q = np.concatenate([q_lift, q_move[1:], q_down[1:]])
        Ts = np.concatenate([Ts_lift, Ts_move[1:], Ts_down[1:]])
        needle_tips = (Ts @ needle_tip_in_tip)[:, :3]
        dq = np.abs(np.diff(q, axis=0)) / ik.JOINT_SPEED_LIMITS
        dtip = np.linalg.norm(np.diff(needle_tips, axis=0), axis=-1)
        speed = np.where(np.arange(len(dtip)) < n_lift + n_move - 1, approach_speed, tip_speed)
        dt = np.maximum(dq.max(axis=-1), dtip / speed)
        return q, np.concatenate([[0.0], np.cumsum(dt)]), Ts
    return failure


@dataclass(frozen=True)
class Retreat:
    """The gripper's way back after a drive, the needle left in the tissue: ``t`` (N,) s,
    ``q`` (N, 6); empty with ``reason`` where there is none."""

    ok: bool
    reason: str
    t: np.ndarray
    q: np.ndarray


def plan_retreat(
    q_end: Any,
    q_home: Any,
    normal: Any,
    T_cam_rcm: np.ndarray,
    *,
    lift: float = 0.010,
    speed: float = 0.015,
) -> Retreat:
    """Releases the needle and takes the gripper back to ``q_home``: straight up along the
    tissue normal by ``lift`` m, then a smooth joint-space move. Speed-limited as the approach
    (``speed`` m/s at the gripper tip, joints within their limits and speed limits)."""
    q_end, q_home = np.asarray(q_end, float), np.asarray(q_home, float)
    normal = _check_normal(normal)
    T_cam_rcm = _check_transform("T_cam_rcm", T_cam_rcm)
    for name, q in (("q_end", q_end), ("q_home", q_home)):
        if q.shape != (6,) or not ik.within_limits(q):
            raise ValueError(f"{name} should be a (6,) configuration within the joint limits")
    T0 = T_cam_rcm @ ik.forward(q_end)
    Ts = np.repeat(T0[None], 12, axis=0)
    Ts[:, :3, 3] += np.linspace(0.0, lift, 12)[:, None] * normal
    q_lift, ok = ik.inverse(_inv(T_cam_rcm) @ Ts)
    if not ok.all():
        q_lift = q_end[None]  # at the edge of the workspace: go home directly
    q_lift[0] = q_end
    tau = np.linspace(0.0, 1.0, 40)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    q_move = q_lift[-1] + s[:, None] * (q_home - q_lift[-1])
    q = np.concatenate([q_lift, q_move[1:]])
    tips = (T_cam_rcm @ ik.forward(q))[:, :3, 3]
    dt = _segment_times(q, tips, speed)
    return Retreat(True, "", np.concatenate([[0.0], np.cumsum(dt)]), q)


def confirm_exits(
    exit_map: ExitMap,
    arms: Mapping[str, np.ndarray],
    q_start: Mapping[str, np.ndarray],
    **drive_options: Any,
) -> tuple[ExitMap, dict[int, DrivePlan]]:
    """Plans the whole motion, approach included, for every viable exit of a map.

    Each viable exit is tried with its arms in order of score, each from its ``q_start``; the
    first arm whose full plan succeeds becomes the exit's arm. An exit none can approach becomes
    non-viable. Returns the confirmed map and the plans by exit index, so that choosing an exit
    drives exactly what was checked.
    """
    viable = exit_map.viable.copy()
    score = exit_map.score.copy()
    arm = list(exit_map.arm)
    per_arm = {name: (v.copy(), sc.copy()) for name, (v, sc) in exit_map.per_arm.items()}
    plans: dict[int, DrivePlan] = {}
    for k in np.flatnonzero(viable):
        candidates = sorted(
            (name for name, (v, _) in per_arm.items() if v[k]),
            key=lambda name: -per_arm[name][1][k],
        )
        for name in candidates:
            plan = plan_drive(
                exit_map.entry, exit_map.exit_points[k], exit_map.normal, arms[name],
                exit_map.needle, arm=name, q_start=q_start[name], **drive_options,
            )  # fmt: skip
            if plan.ok:
                plans[int(k)], arm[k], score[k] = plan, name, per_arm[name][1][k]
                break
            per_arm[name][0][k], per_arm[name][1][k] = False, 0.0
        else:
            viable[k], score[k], arm[k] = False, 0.0, None
    confirmed = replace(exit_map, viable=viable, score=score, arm=tuple(arm), per_arm=per_arm)
    return confirmed, plans


# ---------------------------------------------------------------------------------------------
# Grasp search


def grasp_candidates(base: NeedleSpec | None = None) -> list[NeedleSpec]:
    """Grasps to search: tilt and skew of the needle in the jaws, both tangent and axis signs."""
    base = NeedleSpec() if base is None else base
    out = []
    for tangent_sign in (1, -1):
        for axis_sign in (1, -1):
            for tilt in np.radians(np.arange(-60, 61, 15)):
                for skew in np.radians(np.arange(-60, 61, 15)):
                    out.append(
                        replace(
                            base,
                            tangent_sign=tangent_sign,
                            axis_sign=axis_sign,
                            grasp_tilt=float(tilt),
                            grasp_skew=float(skew),
                        )
                    )
    return out


def best_grasp(
    entry: Any,
    normal: Any,
    arms: Mapping[str, np.ndarray],
    base: NeedleSpec | None = None,
    *,
    n_yaw: int = 36,
    n_arc: int = 40,
) -> tuple[NeedleSpec, ExitMap]:
    """The grasp that makes the most exits viable for this entry (ties: the higher mean score).

    It sweeps ``grasp_candidates(base)`` with coarse maps, then returns the winner and its map
    at the coarse density; replan at full density before driving.
    """
    best, best_key, best_map = None, None, None
    for needle in grasp_candidates(base):
        m = plan_exit_map(entry, normal, arms, needle, n_yaw=n_yaw, n_arc=n_arc)
        key = (int(m.viable.sum()), float(m.score.mean()))
        if best_key is None or key > best_key:
            best, best_key, best_map = needle, key, m
    assert best is not None and best_map is not None
    return best, best_map


# ---------------------------------------------------------------------------------------------
# Background worker


class PlannerWorker:
    """Runs plans on a background thread; the latest request wins.

    ``submit(request)`` never blocks. The worker calls ``plan(request)`` for the newest request
    only; a result whose request was superseded meanwhile is dropped, never delivered. Results
    go to ``on_result(request, result)``, exceptions to ``on_error(request, exc)``, and the
    worker keeps running. ``close()`` stops it.
    """

    def __init__(
        self,
        plan: Callable[[Any], Any],
        on_result: Callable[[Any, Any], None],
        on_error: Callable[[Any, BaseException], None] | None = None,
        *,
        name: str = "planner",
    ) -> None:
        self._plan = plan
        self._on_result = on_result
        self._on_error = on_error or (lambda req, exc: traceback.print_exception(exc))
        self._cond = threading.Condition()
        self._pending: tuple[int, Any] | None = None
        self._seq = 0
        self._closed = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, request: Any) -> int:
        """Queues ``request``, replacing any not yet started; returns its sequence number."""
        with self._cond:
            if self._closed:
                raise RuntimeError("the planner worker is closed")
            self._seq += 1
            self._pending = (self._seq, request)
            self._cond.notify()
            return self._seq

    def cancel(self) -> None:
        """Drops the pending request and any result still being computed."""
        with self._cond:
            self._seq += 1
            self._pending = None

    @property
    def busy(self) -> bool:
        """True while a request is pending or being planned."""
        with self._cond:
            return self._busy or self._pending is not None

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Blocks until nothing is pending or running; True unless it timed out."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._busy or self._pending is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._pending = None
            self._cond.notify_all()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                seq, request = self._pending
                self._pending = None
                self._busy = True
            try:
                result, error = self._plan(request), None
            except Exception as exc:  # delivered to on_error; the worker lives on
                result, error = None, exc
            with self._cond:
                current = seq == self._seq and not self._closed
            try:
                if current and error is None:
                    self._on_result(request, result)
                elif current and error is not None:
                    self._on_error(request, error)
            except Exception as exc:
                traceback.print_exception(exc)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
