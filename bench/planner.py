"""Benchmark: the exit-point map for both arms, batched, against the same map pose by pose.

For n_yaw = 72, 180 and 360 at the default arc density (100 samples per drive plus the exit
instant), it times ``plan_exit_map`` for both default arms (median and p95 over repeats), and
in the same run the same map computed the way the lab's earlier planner did: one IK call per
gripper pose in a Python loop. It checks both give the same viable set, and prints the ratio.
Run: ``python -m app bench planner`` or ``python bench/planner.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import ik
from app.planner import (
    NeedleSpec,
    _inv,
    drive_angles,
    needle_frames,
    plan_exit_map,
)
from app.portals import DEFAULT_PORTALS, TASK_SITE

NORMAL = np.array([0.0, 0.0, -1.0])
CLEARANCE = 0.0005


def pose_by_pose(entry, normal, arms, needle, n_yaw, n_arc=100) -> np.ndarray:
    """The viable set (K,) computed one gripper pose at a time, as the old planner did."""
    yaw = np.linspace(0.0, 2 * np.pi, n_yaw, endpoint=False)
    thetas = drive_angles(needle, n_arc)
    viable = np.zeros(n_yaw, dtype=bool)
    T_needle_tip = needle.T_needle_tip
    for k in range(n_yaw):
        Ts = needle_frames(entry, normal, yaw[k : k + 1], thetas, needle)[0]
        for T_cam_rcm in arms.values():
            T_rcm_cam = _inv(T_cam_rcm)
            ok = True
            for T_cam_needle in Ts:
                T_cam_tip = T_cam_needle @ T_needle_tip
                tip = T_cam_tip[:3, 3]
                pivot = tip - ik.A6 * T_cam_tip[:3, 2]
                if min((tip - entry) @ normal, (pivot - entry) @ normal) < CLEARANCE:
                    ok = False
                    break
                if not ik.inverse(T_rcm_cam @ T_cam_tip).ok:
                    ok = False
                    break
            if ok:
                viable[k] = True
                break
    return viable


def timed(fn, repeats: int) -> tuple[np.ndarray, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times), out


def main() -> None:
    needle = NeedleSpec()
    print("Exit-map benchmark: both default arms, entry at the task site, normal -z")
    print(
        f"({len(drive_angles(needle, 100))} poses per drive; pose by pose = one IK call per pose)"
    )
    header = f"{'n_yaw':>6}{'batched median ms':>19}{'p95 ms':>9}{'pose-by-pose ms':>17}{'ratio':>9}{'viable':>8}{'same':>6}"
    print(header)
    for n_yaw in (72, 180, 360):
        plan_exit_map(TASK_SITE, NORMAL, DEFAULT_PORTALS, needle, n_yaw=n_yaw)  # warm up
        t_batch, m = timed(
            lambda n=n_yaw: plan_exit_map(TASK_SITE, NORMAL, DEFAULT_PORTALS, needle, n_yaw=n),
            repeats=30,
        )
        t_loop, viable = timed(
            lambda n=n_yaw: pose_by_pose(TASK_SITE, NORMAL, DEFAULT_PORTALS, needle, n),
            repeats=1 if n_yaw > 72 else 3,
        )
        same = np.array_equal(viable, m.viable)
        print(
            f"{n_yaw:>6}{np.median(t_batch):>19.1f}{np.percentile(t_batch, 95):>9.1f}"
            f"{np.median(t_loop):>17.0f}{np.median(t_loop) / np.median(t_batch):>8.0f}x"
            f"{int(m.viable.sum()):>8}{'yes' if same else 'NO':>6}"
        )


if __name__ == "__main__":
    main()
