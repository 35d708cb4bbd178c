"""Benchmark: our batched analytic IK against pybullet's numerical IK on the same poses.

Prints poses/s for our IK at 1, 10^3, 10^5 and 10^6 poses, and for pybullet's
``calculateInverseKinematics`` on our URDF at 100 and 1000 iterations, with each one's success
rate (position < 0.1 mm, rotation < 1e-3 rad, within the joint limits) and the speed ratio.
roboticstoolbox-python's ``ikine_LM`` joins the table when that package is installed.
Run: ``python -m app bench`` or ``python bench/ik.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import ik
from app.assets import asset


def success(q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(N,) bool: q reaches T within 0.1 mm and 1e-3 rad, inside the joint limits."""
    ok = ~np.isnan(q).any(axis=-1)
    q_safe = np.where(ok[:, None], q, 0.0)
    T_q = ik.forward(q_safe)
    pos = np.linalg.norm(T_q[:, :3, 3] - T[:, :3, 3], axis=-1)
    R_err = np.swapaxes(T_q[:, :3, :3], -1, -2) @ T[:, :3, :3]
    cos = np.clip((np.trace(R_err, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    return ok & (pos < 1e-4) & (np.arccos(cos) < 1e-3) & ik.within_limits(q_safe)


def time_ours(T: np.ndarray, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        ik.inverse(T)
        best = min(best, time.perf_counter() - t0)
    return best


def pybullet_ik(T: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(
            str(asset("urdf", "psm.urdf")),
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        infos = [
            p.getJointInfo(body, j, physicsClientId=client)
            for j in range(p.getNumJoints(body, physicsClientId=client))
        ]
        tip = next(i[0] for i in infos if i[12].decode() == "tool_tip")
        movable = [i for i in infos if i[2] != p.JOINT_FIXED]
        index = [
            next(k for k, i in enumerate(movable) if i[1].decode() == n) for n in ik.JOINT_NAMES
        ]
        from scipy.spatial.transform import Rotation

        quats = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        out = np.empty((len(T), 6))
        t0 = time.perf_counter()
        for k in range(len(T)):
            sol = p.calculateInverseKinematics(
                body,
                tip,
                T[k, :3, 3].tolist(),
                quats[k].tolist(),
                maxNumIterations=iterations,
                residualThreshold=1e-10,
                physicsClientId=client,
            )
            out[k] = np.asarray(sol)[index]
        return out, time.perf_counter() - t0
    finally:
        p.disconnect(client)


def rtb_ik(T: np.ndarray) -> tuple[np.ndarray, float] | None:
    try:
        import roboticstoolbox as rtb
        from spatialmath import SE3
    except ImportError:
        return None
    links = []
    for i, (theta0, d, a, alpha) in enumerate(ik.DH):
        lim = ik.JOINT_LIMITS[i]
        if ik.PRISMATIC[i]:
            links.append(rtb.PrismaticDH(theta=theta0, a=a, alpha=alpha, qlim=lim))
        else:
            links.append(rtb.RevoluteDH(d=d, a=a, alpha=alpha, offset=theta0, qlim=lim))
    T_6_tip = np.eye(4)
    T_6_tip[:3, :3] = ik.R_6_TIP
    robot = rtb.DHRobot(links, tool=SE3(T_6_tip, check=False))
    out = np.empty((len(T), 6))
    t0 = time.perf_counter()
    for k in range(len(T)):
        sol = robot.ikine_LM(SE3(T[k], check=False), slimit=20, joint_limits=True)
        out[k] = sol.q if sol.success else np.nan
    return out, time.perf_counter() - t0


def main(n_peer: int = 1000) -> None:
    rng = np.random.default_rng(0)
    q_true = ik.random_q(1_000_000, rng)
    T_all = ik.forward(q_true)
    T_peer = T_all[:n_peer]
    rows = []
    ours_per_pose = {}
    for n in (1, 1_000, 100_000, 1_000_000):
        dt = time_ours(T_all[:n], repeats=3 if n >= 100_000 else 20)
        q = ik.inverse(T_all[:n]).q
        m = min(n, n_peer)
        rate = success(q[:m], T_all[:m]).mean()
        ours_per_pose[n] = dt / n
        rows.append((f"analytic IK, batch {n:,}", n / dt, rate, None))
    # pybullet without null-space arguments: its damped least squares converges best that way.
    for iterations in (100, 1000):
        q, dt = pybullet_ik(T_peer, iterations)
        rows.append(
            (f"pybullet IK, {iterations} it", n_peer / dt, success(q, T_peer).mean(), dt / n_peer)
        )
    result = rtb_ik(T_peer[:200])
    if result is not None:
        q, dt = result
        rows.append(
            ("roboticstoolbox ikine_LM", 200 / dt, success(q, T_peer[:200]).mean(), dt / 200)
        )

    print(f"IK benchmark: random poses inside the joint limits ({n_peer} for the peers)")
    print(f"{'solver':<32}{'poses/s':>14}{'success':>10}{'ours (1e5) faster by':>24}")
    for name, rate, ok, per_pose in rows:
        ratio = "" if per_pose is None else f"{per_pose / ours_per_pose[100_000]:,.0f}x"
        print(f"{name:<32}{rate:>14,.0f}{ok:>10.1%}{ratio:>24}")
    if result is None:
        print("(roboticstoolbox-python not installed: its ikine_LM row is left out)")


if __name__ == "__main__":
    main()
