"""Exact, batched forward and inverse kinematics of a da Vinci PSM with a needle-driver tool.

The chain is Table I of Chow et al., "Supervisory Control of a DaVinci Surgical Robot", in
standard DH form ``A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. DH frame 0 sits at the remote
centre of motion (the trocar). The tip frame has its origin at the gripper tip (the frame-6
origin), ``z_tip`` pointing from the jaw pivot ``o5`` to the tip and ``x_tip = -z5``.

Derivation of the inverse (checked by the round-trip tests, not by the printed equations):

* ``z5 = -x_tip`` and ``o5 = p_tip - a6 z_tip`` (eqs. 1-2).
* In frame 4 the shaft axis ``z3`` equals ``y4``, and ``x5``, ``z5`` both lie in the plane normal
  to the wrist-pitch axis ``z4``. That plane therefore contains ``o4 = d3 z3`` and the RCM, so
  ``x5`` is the unit component of ``o5`` normal to ``z5``. The sign is ``+``: within the limits
  ``o5 . x5 = d3 cos(q5) + a5 > 0``. (Eq. 3 as printed has the opposite sign.)
* ``o4 = o5 - a5 x5`` and ``o4 = d3 [cos q1 cos q2, sin q1 cos q2, sin q2]`` with this table's
  ``pi/2 + q2`` offset, so ``d3 = |o4|``, ``q1 = atan2(o4y, o4x)``, ``q2 = asin(o4z / d3)``.
  (Eq. 6a as printed uses the unshifted DH angle.)
* ``z4 = x5 x z5``; then ``q4``, ``q5``, ``q6`` are read off the axes of frames 3, 4 and 5.

Every step is unique for ``|q1| < pi/2``, ``|q2| < pi/2``, ``d3 > 0`` and ``|q5| < pi/2``, which
the joint limits enforce: a pose has at most one solution within them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

A5 = 0.0091  # m, wrist-pitch axis to jaw-yaw axis
A6 = 0.0102  # m, jaw-yaw axis to gripper tip

JOINT_NAMES = (
    "outer_yaw",
    "outer_pitch",
    "outer_insertion",
    "outer_roll",
    "outer_wrist_pitch",
    "outer_wrist_yaw",
)

#: [lower, upper] for q1, q2, d3, q4, q5, q6 (rad, rad, m, rad, rad, rad), section III.A.
JOINT_LIMITS = np.array(
    [
        [-1.0, 1.0],
        [-0.7, 0.7],
        [0.01, 0.23],
        [-2.25, 2.25],
        [-1.57, 1.57],
        [-1.39, 1.39],
    ]
)
JOINT_LIMITS.setflags(write=False)

#: Speed limits for trajectory timing (rad/s, m/s): conservative figures for a PSM under
#: supervised autonomy, well below the hardware's, so a drive is slow enough to watch and stop.
JOINT_SPEED_LIMITS = np.array([0.6, 0.6, 0.05, 2.0, 2.0, 2.0])
JOINT_SPEED_LIMITS.setflags(write=False)

#: Limits are inclusive with this tolerance, so a pose generated at a limit is still accepted.
LIMIT_TOL = 1e-9

# Table I: (theta offset, d, a, alpha) for each joint; the joint variable adds to theta (revolute)
# or to d (prismatic joint 3).
DH = np.array(
    [
        [0.0, 0.0, 0.0, np.pi / 2],
        [np.pi / 2, 0.0, 0.0, np.pi / 2],
        [0.0, 0.0, 0.0, 0.0],
        [np.pi, 0.0, 0.0, np.pi / 2],
        [np.pi / 2, 0.0, A5, -np.pi / 2],
        [np.pi / 2, 0.0, A6, np.pi / 2],
    ]
)
DH.setflags(write=False)
PRISMATIC = (False, False, True, False, False, False)

#: Rotation from DH frame 6 to the tip frame: x_tip = -y6 (= -z5), y_tip = -z6, z_tip = x6.
R_6_TIP = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_6_TIP.setflags(write=False)


class IKResult(NamedTuple):
    """``q`` (..., 6): the analytic solution; ``ok`` (...): True exactly where it is within limits.

    Where ``ok`` is False, ``q`` still holds the closest analytic answer where one exists (so the
    caller can name the joints out of range) and NaN where the pose has none at all.
    """

    q: np.ndarray
    ok: np.ndarray


def _check_q(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim < 1 or q.shape[-1] != 6:
        raise ValueError(f"q should have shape (..., 6) but got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"q should be finite but got {q[~np.isfinite(q)][:3]} among its values")
    return q


def _check_T(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"T should have shape (..., 4, 4) but got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"T should be finite but got {T[~np.isfinite(T)][:3]} among its values")
    return T


def dh_transforms(q: np.ndarray) -> np.ndarray:
    """The six DH link transforms ``A_i(q_i)``: q (..., 6) -> (..., 6, 4, 4)."""
    q = np.asarray(q, dtype=float)
    theta = np.broadcast_to(DH[:, 0], q.shape).copy()
    d = np.broadcast_to(DH[:, 1], q.shape).copy()
    prismatic = np.array(PRISMATIC)
    theta[..., ~prismatic] += q[..., ~prismatic]
    d[..., prismatic] += q[..., prismatic]
    a, alpha = DH[:, 2], DH[:, 3]
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    A = np.zeros((*q.shape, 4, 4))
    A[..., 0, 0] = ct
    A[..., 0, 1] = -st * ca
    A[..., 0, 2] = st * sa
    A[..., 0, 3] = a * ct
    A[..., 1, 0] = st
    A[..., 1, 1] = ct * ca
    A[..., 1, 2] = -ct * sa
    A[..., 1, 3] = a * st
    A[..., 2, 1] = sa
    A[..., 2, 2] = ca
    A[..., 2, 3] = d
    A[..., 3, 3] = 1.0
    return A


def link_frames(q: np.ndarray) -> np.ndarray:
    """DH frames 1..6 in frame 0: q (..., 6) -> (..., 6, 4, 4)."""
    A = dh_transforms(_check_q(q))
    Ts = np.empty_like(A)
    Ts[..., 0, :, :] = A[..., 0, :, :]
    for i in range(1, 6):  # over the six links, not over poses
        Ts[..., i, :, :] = Ts[..., i - 1, :, :] @ A[..., i, :, :]
    return Ts


def forward(q: np.ndarray) -> np.ndarray:
    """Gripper-tip pose in DH frame 0 (the RCM): q (..., 6) -> T_rcm_tip (..., 4, 4)."""
    T = link_frames(q)[..., 5, :, :].copy()
    T[..., :3, :3] = T[..., :3, :3] @ R_6_TIP
    return T


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n[..., None], n


def inverse(T: np.ndarray) -> IKResult:
    """Analytic IK: T_rcm_tip (..., 4, 4) -> IKResult(q (..., 6), ok (...)).

    ``T`` must be a rigid transform (orthonormal rotation); it is not re-orthonormalised.
    """
    T = _check_T(T)
    x_tip, z_tip, p_tip = T[..., :3, 0], T[..., :3, 2], T[..., :3, 3]

    z5 = -x_tip
    o5 = p_tip - A6 * z_tip
    x5, n_perp = _unit(o5 - _dot(o5, z5)[..., None] * z5)
    o4 = o5 - A5 * x5
    d3 = np.linalg.norm(o4, axis=-1)
    q1 = np.arctan2(o4[..., 1], o4[..., 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        q2 = np.arcsin(np.clip(o4[..., 2] / d3, -1.0, 1.0))

    # Frame 3's axes from q1, q2 (A3 is a pure translation along z2).
    c1, s1, c2, s2 = np.cos(q1), np.sin(q1), np.cos(q2), np.sin(q2)
    x3 = np.stack([-c1 * s2, -s1 * s2, c2], axis=-1)
    y3 = np.stack([s1, -c1, np.zeros_like(c1)], axis=-1)
    z3 = np.stack([c1 * c2, s1 * c2, s2], axis=-1)

    # z4 = -sin(q4) x3 + cos(q4) y3, and x4 = -cos(q4) x3 - sin(q4) y3.
    z4 = np.cross(x5, z5)
    q4 = np.arctan2(-_dot(z4, x3), _dot(z4, y3))
    x4 = -np.cos(q4)[..., None] * x3 - np.sin(q4)[..., None] * y3
    # x5 = -sin(q5) x4 + cos(q5) y4 with y4 = z3.
    q5 = np.arctan2(-_dot(x5, x4), _dot(x5, z3))
    # x6 = z_tip = -sin(q6) x5 + cos(q6) y5 with y5 = z5 x x5.
    y5 = np.cross(z5, x5)
    q6 = np.arctan2(-_dot(z_tip, x5), _dot(z_tip, y5))

    q = np.stack([q1, q2, d3, q4, q5, q6], axis=-1)
    # o5 along z5 leaves x5 undefined: no solution at all (the wrist would bend past 90 degrees).
    degenerate = n_perp < 1e-12
    q[degenerate] = np.nan
    return IKResult(q=q, ok=within_limits(q))


def within_limits(q: np.ndarray, tol: float = LIMIT_TOL) -> np.ndarray:
    """q (..., 6) -> (...) bool: every joint inside JOINT_LIMITS, inclusive within ``tol``."""
    q = np.asarray(q, dtype=float)
    with np.errstate(invalid="ignore"):
        inside = (q >= JOINT_LIMITS[:, 0] - tol) & (q <= JOINT_LIMITS[:, 1] + tol)
    return np.all(inside, axis=-1)


def limit_margin(q: np.ndarray) -> np.ndarray:
    """q (..., 6) -> (..., 6): each joint's distance to its nearer limit over half its range.

    1 is mid-range, 0 touches a limit, negative is outside.
    """
    q = np.asarray(q, dtype=float)
    lo, hi = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    half = (hi - lo) / 2
    return 1.0 - np.abs(q - (lo + hi) / 2) / half


def violated_joints(q: np.ndarray, tol: float = LIMIT_TOL) -> list[str]:
    """Names the joints of one configuration q (6,) that are outside their limits, with values.

    Example: ``["outer_wrist_pitch = 1.702 rad > 1.57"]``. An empty list means within limits;
    a NaN q (no analytic solution at all) gives ``["no solution: the jaw pivot lies on the jaw
    axis through the RCM"]``.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"q should have shape (6,) but got {q.shape}")
    if np.any(np.isnan(q)):
        return ["no solution: the jaw pivot lies on the jaw axis through the RCM"]
    out = []
    for i, (name, (lo, hi)) in enumerate(zip(JOINT_NAMES, JOINT_LIMITS, strict=True)):
        unit = "m" if PRISMATIC[i] else "rad"
        if q[i] < lo - tol:
            out.append(f"{name} = {q[i]:.4g} {unit} < {lo:g}")
        elif q[i] > hi + tol:
            out.append(f"{name} = {q[i]:.4g} {unit} > {hi:g}")
    return out


def random_q(n: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """n uniform samples inside JOINT_LIMITS: (n, 6)."""
    rng = np.random.default_rng() if rng is None else rng
    return rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], size=(n, 6))
