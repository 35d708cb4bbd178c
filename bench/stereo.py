"""Stereo cloud accuracy and speed: the scene's tuned matcher against an untuned SGBM baseline.

Run ``python bench/stereo.py [--repeats N]``. Every matcher sees the same renders of the default
scene (the arms at rest and at a few random poses); errors are against the z-buffer at each
cloud point's pixel, coverage is the share of tissue pixels that received a point. The
baseline is OpenCV's StereoSGBM with its defaults (numDisparities 64, blockSize 5, no
smoothness terms, no padding, no refinement, no bias correction), its search window placed
over this rig's disparities. A last row runs the tuned matcher on a parallel rig (no sensor
shift) to show the strip that such a rig cannot match.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import replace

import cv2
import numpy as np

from app import ik
from app.scene import StereoCamera, StereoFrame, StereoMatcher, SurgicalScene


def untuned_sgbm(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """OpenCV defaults apart from the disparity window: (H, W, 3) uint8 pair -> (H, W) px."""
    lo = -32  # this rig's tissue disparities are within a few px of 0
    sgbm = cv2.StereoSGBM_create(minDisparity=lo, numDisparities=64, blockSize=5)
    grey = [cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) for img in (left, right)]
    raw = sgbm.compute(*grey)
    disp = raw.astype(np.float32) / 16.0
    disp[raw < lo * 16] = np.nan
    return disp


def _frames(scene: SurgicalScene, n: int, rng: np.random.Generator) -> list[StereoFrame]:
    """The rest pose, then random poses whose tools stay at least 1 cm above the tissue."""
    frames = [scene.render_stereo()]
    while len(frames) < n:
        qs = {arm: ik.random_q(1, rng)[0] for arm in scene.arms}
        tips = [scene.arms[a] @ ik.forward(q) for a, q in qs.items()]
        if any(T[2, 3] > scene.tissue_height(T[0, 3], T[1, 3]) - 0.010 for T in tips):
            continue
        for arm, q in qs.items():
            scene.set_joint_positions(arm, q)
        frames.append(scene.render_stereo())
    for arm in scene.arms:
        scene.set_joint_positions(arm, scene.home_q(arm))
    return frames


def _evaluate(
    scene: SurgicalScene,
    frames: list[StereoFrame],
    match: Callable[[np.ndarray, np.ndarray], np.ndarray],
    repeats: int,
) -> dict[str, float]:
    errors, covered, tissue, times = [], 0, 0, []
    for frame in frames:
        for _ in range(repeats):
            t0 = time.perf_counter()
            disp = match(frame.left, frame.right)
            cloud = scene.cloud_from_disparity(disp, frame)
            times.append(time.perf_counter() - t0)
        u, v = cloud.pixels[:, 0], cloud.pixels[:, 1]
        errors.append(np.abs(cloud.points[:, 2] - frame.depth[v, u]) * 1e3)
        hit = np.zeros(frame.tissue_mask.shape, bool)
        hit[v, u] = True
        covered += int((hit & frame.tissue_mask).sum())
        tissue += int(frame.tissue_mask.sum())
    err = np.concatenate(errors)
    return {
        "median": float(np.median(err)),
        "p90": float(np.percentile(err, 90)),
        "p99": float(np.percentile(err, 99)),
        "coverage": 100.0 * covered / tissue,
        "match_ms": 1e3 * float(np.median(times)),
    }


def _render_ms(scene: SurgicalScene, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        scene.render_stereo()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(argv: list[str] | None = None) -> None:
    """Prints the comparison table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=4, help="renders to evaluate (first: rest)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per render")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)

    t0 = time.perf_counter()
    scene = SurgicalScene()
    build_s = time.perf_counter() - t0
    frames = _frames(scene, args.poses, rng)
    render_ms = _render_ms(scene, args.repeats)
    bias = np.float32(scene.disparity_bias)
    tuned = scene.matcher
    rows = {
        "tuned (SGBM + LK step)": _evaluate(
            scene, frames, lambda a, b: tuned.compute(a, b) - bias, args.repeats
        ),
        "SGBM stage alone (no LK)": _evaluate(
            scene, frames, replace(tuned, refine=False).compute, args.repeats
        ),
        "untuned SGBM baseline": _evaluate(scene, frames, untuned_sgbm, args.repeats),
    }
    scene.close()

    parallel = SurgicalScene(camera=StereoCamera(convergence=math.inf), calibrate=False)
    pm = StereoMatcher(min_disparity=32, num_disparities=64)
    rows["tuned, parallel rig"] = _evaluate(
        parallel, _frames(parallel, args.poses, np.random.default_rng(0)), pm.compute, args.repeats
    )
    parallel.close()

    print(f"scene build {build_s:.2f} s (incl. bias calibration: {scene.disparity_bias:+.4f} px)")
    print(f"render_stereo {render_ms:.0f} ms (two 640x480 TinyRenderer images), {args.poses} poses")
    print()
    head = f"{'matcher':<26}{'median':>9}{'p90':>9}{'p99':>9}{'cover %':>9}{'match ms':>10}"
    print(head + f"{'total ms':>10}")
    print(f"{'':<26}{'(abs depth error, mm)':^27}")
    for name, r in rows.items():
        print(
            f"{name:<26}{r['median']:>9.3f}{r['p90']:>9.3f}{r['p99']:>9.3f}"
            f"{r['coverage']:>9.1f}{r['match_ms']:>10.0f}{render_ms + r['match_ms']:>10.0f}"
        )
    ours, base = rows["tuned (SGBM + LK step)"], rows["untuned SGBM baseline"]
    print()
    print(
        f"baseline / tuned: median error x{base['median'] / ours['median']:.1f}, "
        f"p90 x{base['p90'] / ours['p90']:.1f}, coverage {base['coverage']:.1f}% -> "
        f"{ours['coverage']:.1f}%, matching time x{ours['match_ms'] / base['match_ms']:.2f}"
    )


if __name__ == "__main__":
    main()
