#!/usr/bin/env python3
"""Side-by-side benchmark of `ofvl solve-pose` and OpenCV's solvePnPRansac.

Generates synthetic correspondence sets (a 640x480 camera, f = 525 px, anywhere in a 10 m
room, looking at scene points 1-6 m away; 1 px Gaussian noise on inlier pixels; outliers are
plausible scene points paired with random pixels), writes them to JSON files, solves them with
both, and prints one markdown table.

Success = camera centre within 5 cm and rotation within 5 deg. A frame the solver reports as
not localized (or OpenCV reports as failed) is a failure with infinite error, so medians are
over all frames. "Wrong" counts frames that came back with a pose outside 5 cm / 5 deg.
Our time is the solver's own per-set time from its JSON (no process start, no parsing);
OpenCV's is measured around solvePnPRansac + solvePnPRefineLM on its inliers.

OpenCV runs in two forms, both with confidence 0.999, the same iteration cap as ours
(100000) and the same 6 px threshold as our default: the classic RANSAC with SOLVEPNP_P3P
(the fastest and most accurate of P3P/AP3P/SQPNP/EPNP at 2, 3, 4 and 6 px on these sets),
and USAC (UsacParams defaults otherwise: MSAC score, inner local optimisation), which is
much faster at high outlier ratios. OpenCV runs single-threaded (it does not parallelise
solvePnPRansac; USAC's parallel mode was slower here); ours uses rayon's default pool.

Uncertainties mimic a network's: log-normal, lower on average for inliers but overlapping.
Our solver runs three times: ordered by them (PROSAC-style), ignoring them (uniform
sampling), and ignoring them on one thread (RAYON_NUM_THREADS=1).

    pip install opencv-python-headless numpy
    cargo build --release -p ofvl-server
    python3 bench/pnp_vs_opencv.py --ofvl target/release/ofvl
"""

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

WIDTH, HEIGHT = 640, 480
K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SUCCESS_T_M, SUCCESS_R_DEG = 0.05, 5.0


def random_rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def make_set(rng, n, outlier_ratio, noise_px=1.0):
    """One frame: camera-to-world pose, pixels, scene points, uncertainties."""
    rotation = random_rotation(rng)  # camera-to-world
    centre = rng.uniform([-5, -5, -2], [5, 5, 2])
    pixels = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(n, 2))
    depth = rng.uniform(1.0, 6.0, size=n)
    rays = np.column_stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(n)])
    points = (rays * depth[:, None]) @ rotation.T + centre
    outliers = int(round(n * outlier_ratio))
    is_inlier = np.arange(n) >= outliers
    observed = pixels + noise_px * rng.normal(size=(n, 2))
    observed[~is_inlier] = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(outliers, 2))
    sigma = np.where(is_inlier, 0.05 * np.exp(0.5 * rng.normal(size=n)), 0.15 * np.exp(0.7 * rng.normal(size=n)))
    order = rng.permutation(n)  # no information in the position of a point
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = rotation, centre
    # Round as the JSON file stores them, so both solvers see the same numbers.
    return {
        "pixels": np.round(observed[order], 4),
        "points": np.round(points[order], 6),
        "uncertainties": np.round(sigma[order], 6),
        "truth": truth,
    }


def write_file(path, cell_sets):
    sets = [
        {
            "name": name,
            "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
            "pixels": s["pixels"].tolist(),
            "points": s["points"].tolist(),
            "uncertainties": s["uncertainties"].tolist(),
            "ground_truth": s["truth"].tolist(),
        }
        for name, s in cell_sets
    ]
    with open(path, "w") as f:
        json.dump({"sets": sets}, f)


def pose_error(rotation, centre, truth):
    t_err = float(np.linalg.norm(centre - truth[:3, 3]))
    cos = (np.trace(rotation.T @ truth[:3, :3]) - 1.0) / 2.0
    r_err = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
    return t_err, r_err


def run_ofvl(binary, path, ignore_uncertainties, threads=None):
    command = [binary, "solve-pose", path] + (["--ignore-uncertainties"] if ignore_uncertainties else [])
    env = dict(os.environ, **({"RAYON_NUM_THREADS": str(threads)} if threads else {}))
    out = subprocess.run(command, check=True, capture_output=True, text=True, env=env).stdout
    results = []
    for line in out.splitlines():
        report = json.loads(line)
        if "error" in report:
            sys.exit(f"ofvl refused set {report['index']}: {report['error']}")
        results.append(report)
    return results


def ofvl_outcomes(reports, sets):
    outcomes = []
    for report, (_, s) in zip(reports, sets):
        pose = report.get("pose")
        if report["verdict"]["status"] != "localized" or pose is None:
            outcomes.append((None, report["time_ms"]["total"]))
            continue
        rotation = np.array(pose["rotation"])
        centre = np.array(pose["translation"])
        outcomes.append((pose_error(rotation, centre, s["truth"]), report["time_ms"]["total"]))
    return outcomes


def run_opencv(s, args, usac):
    obj = np.ascontiguousarray(s["points"], dtype=np.float64)
    img = np.ascontiguousarray(s["pixels"], dtype=np.float64)
    if usac:
        params = cv2.UsacParams()
        params.confidence = 0.999
        params.maxIterations = args.opencv_iterations
        params.threshold = args.opencv_threshold
    start = time.perf_counter()
    if usac:
        ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K.copy(), None, params=params)
    else:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K, None,
            iterationsCount=args.opencv_iterations,
            reprojectionError=args.opencv_threshold,
            confidence=0.999,
            flags=cv2.SOLVEPNP_P3P,
        )
    if ok and inliers is not None and len(inliers) >= 4:
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    elapsed_ms = (time.perf_counter() - start) * 1e3
    if not ok:
        return None, elapsed_ms
    r_wc, _ = cv2.Rodrigues(rvec)
    rotation = r_wc.T
    centre = -r_wc.T @ tvec.ravel()
    return pose_error(rotation, centre, s["truth"]), elapsed_ms


def summarize(outcomes):
    errors = [e for e, _ in outcomes]
    success = sum(1 for e in errors if e and e[0] <= SUCCESS_T_M and e[1] <= SUCCESS_R_DEG)
    wrong = sum(1 for e in errors if e and not (e[0] <= SUCCESS_T_M and e[1] <= SUCCESS_R_DEG))
    t = np.median([e[0] if e else math.inf for e in errors])
    r = np.median([e[1] if e else math.inf for e in errors])
    ms = np.median([ms for _, ms in outcomes])
    return success / len(outcomes), wrong, r, t, ms


def fmt_err(value, scale, digits):
    return "inf" if not math.isfinite(value) else f"{value * scale:.{digits}f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ofvl", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", "target"), "release", "ofvl"))
    parser.add_argument("--sets", type=int, default=50, help="sets per cell")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1200, 4800])
    parser.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.3, 0.6, 0.8, 0.9])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--opencv-iterations", type=int, default=100000)
    parser.add_argument("--opencv-threshold", type=float, default=6.0)
    parser.add_argument("--workdir", default=None, help="keep the JSON files here")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    workdir = args.workdir or tempfile.mkdtemp(prefix="pnp-bench-")
    os.makedirs(workdir, exist_ok=True)
    rng = np.random.default_rng(args.seed)

    rows = []
    for n in args.sizes:
        for ratio in args.outliers:
            cell = [(f"n{n}_o{int(round(ratio * 100))}_{k}", make_set(rng, n, ratio)) for k in range(args.sets)]
            path = os.path.join(workdir, f"n{n}_o{int(round(ratio * 100))}.json")
            write_file(path, cell)
            ours = ofvl_outcomes(run_ofvl(args.ofvl, path, False), cell)
            uniform = ofvl_outcomes(run_ofvl(args.ofvl, path, True), cell)
            single = ofvl_outcomes(run_ofvl(args.ofvl, path, True, threads=1), cell)
            classic = [run_opencv(s, args, usac=False) for _, s in cell]
            usac = [run_opencv(s, args, usac=True) for _, s in cell]
            rows.append((n, ratio, summarize(ours), summarize(uniform), summarize(single), summarize(classic), summarize(usac)))
            print(f"done n={n} outliers={ratio:.0%}", file=sys.stderr)

    print(f"{args.sets} sets per row; success = within {SUCCESS_T_M * 100:.0f} cm / {SUCCESS_R_DEG:.0f} deg; "
          f"medians over all sets (failures count as infinite); OpenCV: {args.opencv_iterations} iterations max, "
          f"confidence 0.999, {args.opencv_threshold} px, then RefineLM; ofvl: default options.")
    print()
    print("| points | outliers | solver | success | wrong poses | median rot (deg) | median t (cm) | median time (ms) |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|")
    for n, ratio, *summaries in rows:
        names = ["ofvl (uncertainty order)", "ofvl (uniform)", "ofvl (uniform, 1 thread)", "OpenCV P3P RANSAC",
                 "OpenCV USAC"]
        for name, (success, wrong, r, t, ms) in zip(names, summaries):
            print(f"| {n} | {ratio:.0%} | {name} | {success:.0%} | {wrong} | {fmt_err(r, 1, 3)} | {fmt_err(t, 100, 2)} | {ms:.2f} |")


if __name__ == "__main__":
    main()
