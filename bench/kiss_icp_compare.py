#!/usr/bin/env python3
"""The PyPI `kiss-icp` package on the same 3D scans as `relockit lidar-odometry`, with its drift and
time per scan printed beside relockit's.

    python3 -m venv /tmp/kiss && /tmp/kiss/bin/pip install kiss-icp numpy
    relockit lidar-odometry BENCHMARK --sequence SEQ          # writes BENCHMARK/lidar_odometry/SEQ.json
    /tmp/kiss/bin/python bench/kiss_icp_compare.py BENCHMARK SEQ [--deskew]

The scans are relockit's PLY files (`sequences/SEQ/lidar/spinning/NNNNNN.ply`, binary little-endian
x, y, z, intensity as float, ring as ushort), read with numpy. Both tools run with the same settings
(1 m voxels, 2..100 m range, 20 points per voxel, initial threshold 2 m, deskewing off unless asked).
The drift is KITTI's relative translation error over segments of 100, 200, ... m that fit in the
drive (half the drive when it is shorter than 100 m), starting every 10 scans, computed here exactly
as relockit computes it (`align/src/odometry.rs::drift`).
"""
import json
import sys
import time
from pathlib import Path

import numpy as np


def read_ply(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise SystemExit(f"{path}: not a binary little-endian PLY")
    n = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    types = {"float": "<f4", "ushort": "<u2", "uchar": "u1", "double": "<f8", "uint": "<u4"}
    props = [l.split() for l in header if l.startswith("property")]
    dtype = np.dtype([(p[2], types[p[1]]) for p in props])
    body = data[end:]
    if len(body) < n * dtype.itemsize:
        raise SystemExit(f"{path}: truncated ({len(body)} bytes for {n} points)")
    v = np.frombuffer(body, dtype=dtype, count=n)
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)


def read_tum(path):
    rows = [l.split() for l in path.read_text().splitlines() if l.strip() and not l.startswith("#")]
    poses = []
    for r in rows:
        t = np.array([float(x) for x in r[1:4]])
        qx, qy, qz, qw = (float(x) for x in r[4:8])
        poses.append(pose(t, (qx, qy, qz, qw)))
    return poses


def pose(t, q):
    qx, qy, qz, qw = q
    n = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    r = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def drift(est, truth, step=10):
    n = min(len(est), len(truth))
    dist = np.concatenate([[0.0], np.cumsum([np.linalg.norm(truth[i + 1][:3, 3] - truth[i][:3, 3]) for i in range(n - 1)])])
    total = dist[-1]
    lengths = [100.0 * k for k in range(1, 9) if 100.0 * k < total] or [total / 2]
    t_err, r_err = [], []
    for i in range(0, n, step):
        for length in lengths:
            js = np.nonzero(dist[i:] - dist[i] >= length)[0]
            if len(js) == 0:
                continue
            j = i + js[0]
            gt = np.linalg.inv(truth[i]) @ truth[j]
            es = np.linalg.inv(est[i]) @ est[j]
            e = np.linalg.inv(gt) @ es
            t_err.append(np.linalg.norm(e[:3, 3]) / length)
            angle = np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))
            r_err.append(np.degrees(angle) / length * 100)
    return 100 * float(np.mean(t_err)), float(np.mean(r_err)), total, len(t_err)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    deskew = "--deskew" in sys.argv
    if len(args) != 2:
        raise SystemExit(__doc__)
    bench, seq = Path(args[0]), args[1]
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    manifest = json.loads((bench / "benchmark.json").read_text())
    lidar = next(l for l in manifest["lidars"] if l["kind"] == "spinning")
    vfl = lidar["vehicle_from_lidar"]
    vehicle_from_lidar = pose(np.array(vfl["translation"]), vfl["quaternion_xyzw"])
    folder = bench / "sequences" / seq / "lidar" / lidar["name"]
    scans = sorted(folder.glob("*.ply"))
    truth = read_tum(folder / "poses_gt.txt")
    cfg = KISSConfig()
    cfg.data.max_range = 100.0
    cfg.data.min_range = 2.0
    cfg.data.deskew = deskew
    cfg.mapping.voxel_size = 1.0
    cfg.mapping.max_points_per_voxel = 20
    odom = KissICP(config=cfg)
    poses, secs = [], 0.0
    for path in scans:
        pts = read_ply(path)
        stamps = np.zeros(len(pts))
        t0 = time.perf_counter()
        odom.register_frame(pts, stamps)
        secs += time.perf_counter() - t0
        poses.append(vehicle_from_lidar @ odom.last_pose @ np.linalg.inv(vehicle_from_lidar))
    t_pct, r_deg, total, segments = drift(poses, truth)
    print(f"{seq}: {len(scans)} scans, {total:.0f} m")
    print(f"  kiss-icp : drift {t_pct:.2f} % ({r_deg:.3f} deg/100 m, {segments} segments), {1e3 * secs / len(scans):.1f} ms per scan")
    mine = bench / "lidar_odometry" / f"{seq}.json"
    if mine.is_file():
        r = json.loads(mine.read_text())["run"]
        d = r.get("drift") or {}
        print(
            f"  relockit : drift {d.get('translation_percent', float('nan')):.2f} % "
            f"({d.get('rotation_deg_per_100m', float('nan')):.3f} deg/100 m, {d.get('segments', 0)} segments), "
            f"{r['ms_per_scan']:.1f} ms per scan"
        )
    else:
        print(f"  (no {mine}: run `relockit lidar-odometry {bench} --sequence {seq}` for relockit's figures)")


if __name__ == "__main__":
    main()
