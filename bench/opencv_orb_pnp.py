#!/usr/bin/env python3
"""OpenCV's ORB + solvePnPRansac on the pairs of a relockit benchmark split, scored as `relockit
evaluate` scores, printed beside relockit's `indirect` results for the same pairs.

    python3 -m venv /tmp/ocv && /tmp/ocv/bin/pip install opencv-python-headless numpy
    relockit evaluate BENCH --split test --method indirect --out OUT
    /tmp/ocv/bin/python bench/opencv_orb_pnp.py BENCH --split test --relockit OUT/indirect/results.csv

OpenCV side (the standard pipeline a reviewer would reach for): `ORB_create(nfeatures=1000,
scaleFactor=1.2, nlevels=8, fastThreshold=10)` with the patch and border sized for the image
(patchSize 15 and edgeThreshold 8 below 384 px, OpenCV's 31 / 31 above), Hamming kNN matching with
a 0.8 ratio test, reference keypoints back-projected with the reference depth (valid and at most
80 m), `solvePnPRansac` (EPnP, 1000 iterations, 2 px, confidence 0.999) and `solvePnPRefineLM` on
the inliers. A pair fails (error infinite) with fewer than 6 matches with depth or 15 inliers,
relockit's `min_inliers`.

Scoring, for both: the translation error of the estimated `refcam_from_querycam` against the truth
in `pairs/SPLIT.csv`, failures infinite; AUC = mean over pairs of 1 - min(error, 1 m); the
fractions under 0.1 and 0.25 m; per weather pair; with `--relockit`, the AUC difference and its
95 % moving-block bootstrap interval. relockit's rows are matched to the pairs by (sequence,
frame, camera) of reference and query.
"""
import argparse
import csv
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np


def weather(manifest, seq):
    for s in manifest["sequences"]:
        if s["name"] == seq:
            return s["weather"]
    return seq.split("__")[-1]


def intrinsics(manifest, camera):
    for c in manifest["rig"]["cameras"]:
        if c["name"] == camera:
            i = c["intrinsics"]
            return np.array([[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1]], float), (i["width"], i["height"])
    raise SystemExit(f"benchmark.json: no camera {camera!r} in the rig")


def truth(row):
    m = np.eye(4)
    vals = [float(row[k]) for k in ["r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21", "r22", "tz"]]
    m[:3, :4] = np.array(vals).reshape(3, 4)
    return m


def track(bench, manifest, row, orb, matcher):
    """refcam_from_querycam (4x4) or None, and the reason."""
    k, (w, h) = intrinsics(manifest, row["ref_camera"])
    kq, _ = intrinsics(manifest, row["query_camera"])
    seq = bench / "sequences"
    frame = lambda f: f"{int(f):06d}.png"
    ref = cv2.imread(str(seq / row["ref_sequence"] / row["ref_camera"] / "rgb" / frame(row["ref_frame"])), cv2.IMREAD_GRAYSCALE)
    qry = cv2.imread(str(seq / row["query_sequence"] / row["query_camera"] / "rgb" / frame(row["query_frame"])), cv2.IMREAD_GRAYSCALE)
    dep = cv2.imread(str(seq / row["ref_sequence"] / row["ref_camera"] / "depth" / frame(row["ref_frame"])), cv2.IMREAD_UNCHANGED)
    if ref is None or qry is None or dep is None:
        return None, "an image is missing"
    depth = dep.astype(np.float64) / float(manifest["depth_scale"])
    kr, dr = orb.detectAndCompute(ref, None)
    kq_, dq = orb.detectAndCompute(qry, None)
    if dr is None or dq is None or len(kr) < 2 or len(kq_) < 2:
        return None, "too few keypoints"
    obj, img = [], []
    for pair in matcher.knnMatch(dq, dr, k=2):
        if len(pair) < 2 or pair[0].distance >= 0.8 * pair[1].distance:
            continue
        m = pair[0]
        u, v = kr[m.trainIdx].pt
        x, y = int(round(u)), int(round(v))
        if not (0 <= x < w and 0 <= y < h):
            continue
        z = depth[y, x]
        if not (0 < z <= 80.0):
            continue
        obj.append([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])
        img.append(kq_[m.queryIdx].pt)
    if len(obj) < 6:
        return None, f"{len(obj)} matches with depth"
    obj = np.array(obj, np.float64)
    img = np.array(img, np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, kq, None, iterationsCount=1000, reprojectionError=2.0, confidence=0.999, flags=cv2.SOLVEPNP_EPNP
    )
    if not ok or inl is None or len(inl) < 15:
        return None, f"{0 if inl is None else len(inl)} inliers"
    inl = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], kq, None, rvec, tvec)
    r, _ = cv2.Rodrigues(rvec)
    q_from_r = np.eye(4)
    q_from_r[:3, :3], q_from_r[:3, 3] = r, tvec[:, 0]
    return np.linalg.inv(q_from_r), ""


def key(r):
    return (r["ref_sequence"], int(r["ref_frame"]), r["ref_camera"], r["query_sequence"], int(r["query_frame"]), r["query_camera"])


def figures(errors):
    e = np.minimum(np.array(errors, float), 1.0)
    return {
        "auc": float(np.mean(1.0 - e)),
        "lt_0.1": float(np.mean(np.array(errors) < 0.1)),
        "lt_0.25": float(np.mean(np.array(errors) < 0.25)),
        "failed": int(np.sum(~np.isfinite(np.array(errors, float)))),
    }


def bootstrap_difference(a, b, block=20, resamples=2000, seed=1):
    """AUC(a) - AUC(b) on the same pairs and its 95 % moving-block bootstrap interval (blocks of
    consecutive pairs, as `relockit evaluate` computes its intervals)."""
    d = np.array([(1 - min(x, 1.0)) - (1 - min(y, 1.0)) for x, y in zip(a, b)])
    n = len(d)
    block = max(1, min(block, n))
    rng = np.random.default_rng(seed)
    starts = np.arange(n - block + 1)
    means = []
    for _ in range(resamples):
        idx = np.concatenate([np.arange(s, s + block) for s in rng.choice(starts, size=-(-n // block))])[:n]
        means.append(d[idx].mean())
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("benchmark", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--relockit", type=Path, help="relockit's results.csv of the same split (indirect)")
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--write", type=Path, help="write OpenCV's per-pair errors (CSV) here")
    a = ap.parse_args()
    manifest = json.loads((a.benchmark / "benchmark.json").read_text())
    rows = list(csv.DictReader(open(a.benchmark / "pairs" / f"{a.split}.csv")))
    if a.limit:
        rows = rows[: a.limit]
    if not rows or "tx" not in rows[0]:
        sys.exit(f"{a.benchmark}/pairs/{a.split}.csv: no pairs with ground truth")
    cv2.setNumThreads(1)
    cv2.setRNGSeed(0)
    methods = defaultdict(dict)
    t0 = time.perf_counter()
    for row in rows:
        small = min(intrinsics(manifest, row["ref_camera"])[1]) < 384
        orb = cv2.ORB_create(
            nfeatures=1000, scaleFactor=1.2, nlevels=8, fastThreshold=10,
            edgeThreshold=8 if small else 31, patchSize=15 if small else 31,
        )
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        est, _reason = track(a.benchmark, manifest, row, orb, matcher)
        gt = truth(row)
        err = math.inf if est is None else float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))
        methods["OpenCV ORB + solvePnPRansac"][key(row)] = err
    per_pair_ms = 1e3 * (time.perf_counter() - t0) / len(rows)
    if a.write:
        with open(a.write, "w", newline="") as f:
            out = csv.writer(f)
            out.writerow(["ref_sequence", "ref_frame", "ref_camera", "query_sequence", "query_frame", "query_camera", "translation_error_m"])
            for k, e in methods["OpenCV ORB + solvePnPRansac"].items():
                out.writerow([*k, e])
    if a.relockit:
        got = {key(r): float(r["translation_error_m"]) for r in csv.DictReader(open(a.relockit))}
        missing = [k for k in methods["OpenCV ORB + solvePnPRansac"] if k not in got]
        if missing:
            sys.exit(f"{a.relockit}: {len(missing)} of {len(rows)} pairs missing (first {missing[0]}): evaluate the same split")
        methods["relockit indirect"] = {k: got[k] for k in methods["OpenCV ORB + solvePnPRansac"]}
    pairs = {key(r): f'{weather(manifest, r["ref_sequence"])} -> {weather(manifest, r["query_sequence"])}' for r in rows}
    names = sorted(set(pairs.values()))
    print(f"{a.benchmark} {a.split}: {len(rows)} pairs (OpenCV {cv2.__version__}, {per_pair_ms:.1f} ms per pair on one thread)")
    print("| method | all AUC | < 0.1 m | < 0.25 m | failed | " + " | ".join(f"{n} AUC" for n in names) + " |")
    print("| --- " * (5 + len(names)) + "|")
    for m, errs in methods.items():
        f = figures(list(errs.values()))
        by = [figures([e for k, e in errs.items() if pairs[k] == n])["auc"] for n in names]
        print(f"| {m} | {f['auc']:.3f} | {f['lt_0.1']:.3f} | {f['lt_0.25']:.3f} | {f['failed']} | " + " | ".join(f"{v:.3f}" for v in by) + " |")
    if len(methods) == 2:
        (na, ea), (nb, eb) = list(methods.items())[::-1]
        keys = list(ea)
        diff, lo, hi = bootstrap_difference([ea[k] for k in keys], [eb[k] for k in keys])
        print(f"\nAUC {na} - {nb}: {diff:+.3f}, 95 % interval [{lo:+.3f}, {hi:+.3f}] (moving blocks of 20 pairs, 2000 resamples, seed 1)")


if __name__ == "__main__":
    main()
