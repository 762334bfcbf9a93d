#!/usr/bin/env python3
"""How far is each test view from the views a scene was trained on, and does accuracy depend
on it?

Scene coordinate regression learns the appearance of a room as the training cameras saw it;
a test camera far from every training camera sees surfaces at other scales and angles. This
script measures that gap for a scene in the 7-Scenes layout and, given the evaluation file
that `ofvl eval` writes (MODEL/evaluations/NAME.json, one result per test frame), breaks the
accuracy down by it.

For each test frame: the distance from its camera centre to the nearest training camera
centre, and the smallest angle between its optical axis and that of any training camera
within 0.5 m ("a similar view": within 0.5 m and 30 deg). Also the share of its surface points
(every 16th pixel with depth) that lie within 5 cm of a training frame's surface point
(every 8th pixel of every 2nd training frame), so that "never seen" and "seen from elsewhere"
can be told apart.

    pip install numpy pillow
    python3 bench/viewpoint_gap.py --scene data/new-room/scene-000 \
        [--evaluation MODEL/evaluations/new-room.json]
"""

import argparse
import glob
import json
import os
import sys

import numpy as np
from PIL import Image

VOXEL_M = 0.05
NEAR_M = 0.5
SIMILAR_DEG = 30.0
DISTANCE_BINS = [0.0, 0.25, 0.5, 1.0, 2.0, float("inf")]


def split_sequences(scene, split_file):
    path = os.path.join(scene, split_file)
    with open(path) as f:
        names = [line.strip() for line in f if line.strip()]
    sequences = []
    for name in names:
        if not name.lower().startswith("sequence"):
            sys.exit(f"{path}: expected lines like 'sequence1', got {name!r}")
        sequences.append("seq-%02d" % int(name[len("sequence"):]))
    return sequences


def frame_stems(scene, sequence, step=1):
    poses = sorted(glob.glob(os.path.join(scene, sequence, "frame-*.pose.txt")))
    if not poses:
        sys.exit(f"{os.path.join(scene, sequence)}: no frame-*.pose.txt")
    return [p[: -len(".pose.txt")] for p in poses[::step]]


def surface_points(stem, intrinsics, stride):
    depth = np.array(Image.open(stem + ".depth.png")).astype(np.float64) / 1000.0
    pose = np.loadtxt(stem + ".pose.txt")
    scale = depth.shape[1] / intrinsics["width"]
    fx, fy = intrinsics["fx"] * scale, intrinsics["fy"] * scale
    cx, cy = intrinsics["cx"] * scale, intrinsics["cy"] * scale
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[v, u]
    ok = z > 0
    x = (u[ok] - cx) / fx * z[ok]
    y = (v[ok] - cy) / fy * z[ok]
    camera = np.stack([x, y, z[ok], np.ones_like(x)], 1)
    return (camera @ pose.T)[:, :3], pose


def voxel_keys(points):
    return np.floor(points / VOXEL_M).astype(np.int64)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", required=True)
    parser.add_argument("--evaluation", help="MODEL/evaluations/NAME.json from ofvl eval")
    args = parser.parse_args()

    with open(os.path.join(args.scene, "calibration.json")) as f:
        intrinsics = json.load(f)

    seen = set()
    cameras = []
    for sequence in split_sequences(args.scene, "TrainSplit.txt"):
        for stem in frame_stems(args.scene, sequence, 2):
            points, pose = surface_points(stem, intrinsics, 8)
            cameras.append(pose)
            seen.update(map(tuple, voxel_keys(points)))
    cameras = np.array(cameras)
    neighbours = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]

    gaps = {}
    for sequence in split_sequences(args.scene, "TestSplit.txt"):
        for stem in frame_stems(args.scene, sequence):
            points, pose = surface_points(stem, intrinsics, 16)
            keys = voxel_keys(points)
            covered = sum(
                any((k[0] + a, k[1] + b, k[2] + c) in seen for a, b, c in neighbours)
                for k in keys
            )
            distances = np.linalg.norm(cameras[:, :3, 3] - pose[:3, 3], axis=1)
            near = distances < NEAR_M
            cosines = np.clip((cameras[near, :3, 2] * pose[:3, 2]).sum(1), -1.0, 1.0)
            angle = float(np.degrees(np.arccos(cosines.max()))) if near.any() else 180.0
            gaps[os.path.realpath(stem)] = {
                "distance": float(distances.min()),
                "angle": angle,
                "covered": covered / max(len(keys), 1),
            }

    values = list(gaps.values())
    distance = np.array([g["distance"] for g in values])
    similar = np.array([g["angle"] < SIMILAR_DEG for g in values])
    covered = np.array([g["covered"] for g in values])
    print(f"{args.scene}: {len(values)} test frames")
    print(
        f"- nearest training camera: median {np.median(distance):.2f} m, "
        f"90th percentile {np.percentile(distance, 90):.2f} m"
    )
    print(
        f"- with a similar training view (within {NEAR_M} m and {SIMILAR_DEG:.0f} deg): "
        f"{100 * similar.mean():.0f} %"
    )
    print(
        f"- surface within {100 * VOXEL_M:.0f} cm of a training frame's surface: median "
        f"{100 * np.median(covered):.0f} % of a frame's points; frames with at least 80 %: "
        f"{100 * (covered >= 0.8).mean():.0f} %"
    )
    print(
        "- frames whose surface was mostly never seen in training: "
        + ", ".join(
            f"{100 * (covered < share).mean():.0f} % under {100 * share:.0f} % seen"
            for share in (0.2, 0.5)
        )
    )
    if not args.evaluation:
        return

    with open(args.evaluation) as f:
        results = json.load(f)["frames"]
    rows = {i: [0, 0, 0] for i in range(len(DISTANCE_BINS) - 1)}
    matched = 0
    for result in results:
        stem = os.path.realpath(result["frame"])[: -len(".color.png")]
        gap = gaps.get(stem)
        if gap is None:
            continue
        matched += 1
        b = np.searchsorted(DISTANCE_BINS, gap["distance"], side="right") - 1
        error = result["error"]
        rows[b][0] += 1
        if error and error["translation_m"] <= 0.05 and error["rotation_deg"] <= 5:
            rows[b][1] += 1
        if error and error["translation_m"] <= 0.20 and error["rotation_deg"] <= 10:
            rows[b][2] += 1
    if matched == 0:
        sys.exit(f"{args.evaluation}: none of its frames is a test frame of {args.scene}")
    print(f"\n{matched} evaluated frames by distance to the nearest training camera:\n")
    print("| distance | frames | within 5 cm / 5 deg | within 20 cm / 10 deg |")
    print("|---|---:|---:|---:|")
    for b, (frames, five, twenty) in rows.items():
        if frames == 0:
            continue
        low, high = DISTANCE_BINS[b], DISTANCE_BINS[b + 1]
        label = f"{low:.2f}-{high:.2f} m" if high != float("inf") else f"> {low:.2f} m"
        print(
            f"| {label} | {frames} | {100 * five / frames:.0f} % | {100 * twenty / frames:.0f} % |"
        )


if __name__ == "__main__":
    main()
