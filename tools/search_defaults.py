"""Searches the grasp and the portals of the default scene with the batched IK.

Naive choices give no viable exit at all: with the needle axis along the jaws the wrist cannot
turn the needle through its drive. This sweeps, for the first arm, portals (elevation, azimuth,
roll of the yaw axis about the shaft, at 12 cm from the task site) times grasps (tilt of the
needle about its wire, skew in the jaws, tangent and axis signs), scoring each by the smallest
viable fraction of exits over a set of entries around the task site with tilted normals; a
setting must leave some exits non-viable to be informative. Then, for the chosen grasp, it
sweeps the second arm's portal the same way. Run: ``python tools/search_defaults.py``; its
output is recorded in app/portals.py and app/planner.py.
"""

from __future__ import annotations

import itertools
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.planner import NeedleSpec, plan_exit_map
from app.portals import TASK_SITE, portal_pose

DISTANCE = 0.12
# Realistic bounds: shafts at least 45 degrees above the tissue (the ports sit above the site,
# not beside it), and the needle axis within 45 degrees of the jaws, as surgeons hold it.
ELEVATIONS = (45, 50, 55, 60, 65, 70, 75)
MAX_TILT = 45


def entries() -> list[tuple[np.ndarray, np.ndarray]]:
    """Entries across the central task region, with normals tilted up to 10 degrees."""
    out = []
    for dx, dy, tx, ty in [
        (0.0, 0.0, 0.0, 0.0),
        (0.006, 0.004, 8.0, 0.0),
        (-0.006, -0.004, 0.0, -8.0),
        (-0.005, 0.005, -6.0, 6.0),
        (0.005, -0.005, 6.0, 6.0),
    ]:
        n = np.array([math.sin(math.radians(tx)), math.sin(math.radians(ty)), -1.0])
        out.append((TASK_SITE + [dx, dy, 0.0], n / np.linalg.norm(n)))
    return out


def evaluate(arms, needle, cases, n_yaw=36, n_arc=40):
    fractions, scores = [], []
    for entry, normal in cases:
        m = plan_exit_map(entry, normal, arms, needle, n_yaw=n_yaw, n_arc=n_arc)
        fractions.append(m.viable.mean())
        scores.append(m.score[m.viable].mean() if m.viable.any() else 0.0)
    informative = max(fractions) < 0.95
    return (min(fractions) if informative else 0.0, float(np.mean(scores))), fractions


def grasps(tilts, skews):
    base = NeedleSpec()
    for ts, axs, tilt, skew in itertools.product((1, -1), (1, -1), tilts, skews):
        yield replace(
            base,
            tangent_sign=ts,
            axis_sign=axs,
            grasp_tilt=math.radians(tilt),
            grasp_skew=math.radians(skew),
        )


def search_arm(azimuths, elevations, rolls, needles, cases):
    best = None
    for az, el, roll in itertools.product(azimuths, elevations, rolls):
        T = portal_pose(TASK_SITE, DISTANCE, math.radians(az), math.radians(el), math.radians(roll))
        for needle in needles:
            key, fr = evaluate({"a": T}, needle, cases)
            if best is None or key > best[0]:
                best = (key, (az, el, roll), needle, fr)
    return best


def main() -> None:
    cases = entries()
    coarse = list(grasps(range(-45, 46, 15), range(-60, 61, 30)))
    key, portal, needle, fr = search_arm(
        (160, 180, 200), ELEVATIONS, (0, 90, 180, 270), coarse, cases[:3]
    )
    print(f"psm1 coarse: {key} portal (az, el, roll) {portal} grasp {needle}")
    az, el, roll = portal
    t0, s0 = round(math.degrees(needle.grasp_tilt)), round(math.degrees(needle.grasp_skew))
    fine = [
        replace(needle, grasp_tilt=math.radians(t), grasp_skew=math.radians(s))
        for t in range(max(t0 - 20, -MAX_TILT), min(t0 + 21, MAX_TILT + 1), 10)
        for s in range(s0 - 20, s0 + 21, 10)
    ]
    key, portal, needle, fr = search_arm(
        (az - 10, az, az + 10), [e for e in (el - 10, el - 5, el, el + 5, el + 10) if e >= ELEVATIONS[0]],
        (roll - 45, roll, roll + 45), fine, cases,
    )  # fmt: skip
    print(f"psm1 fine: {key} portal (az, el, roll) {portal} viable fractions {np.round(fr, 2)}")
    print(f"  grasp tilt {math.degrees(needle.grasp_tilt):.0f} deg, skew "
          f"{math.degrees(needle.grasp_skew):.0f} deg, tangent {needle.tangent_sign}, "
          f"axis {needle.axis_sign}")  # fmt: skip
    key2, portal2, _, fr2 = search_arm((-20, 0, 20), ELEVATIONS, range(0, 360, 45), [needle], cases)
    print(f"psm2: {key2} portal (az, el, roll) {portal2} viable fractions {np.round(fr2, 2)}")


if __name__ == "__main__":
    main()
