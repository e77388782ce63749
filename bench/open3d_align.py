#!/usr/bin/env python3
"""Open3D's standard registration pipeline on the clouds `relockit bench align` wrote, or on the
very windows `align-sequences` registered.

    apt-get install libusb-1.0-0    # Debian: open3d's module imports it
    python3 -m venv /tmp/o3d && /tmp/o3d/bin/pip install open3d-cpu numpy
    relockit bench align --out bench-out/align
    /tmp/o3d/bin/python bench/open3d_align.py bench-out/align

    relockit align-sequences BENCH --reference R --query Q --export-windows WIN
    /tmp/o3d/bin/python bench/open3d_align.py --windows WIN/R__Q

With `--windows`, each `window_NNNN/` (reference.ply, query.ply, truth.txt, relockit.json) is
registered by Open3D from scratch (global registration + ICP: the paper's procedure) and its
error against the truth is printed beside relockit's on the same clouds, with the time per window
of both (relockit's also per stage, the line before the last), and the fraction of windows where
relockit's translation error is the lower. Open3D's
result per window is kept in `window_NNNN/open3d.json` (keyed by the clouds' SHA-1) and reused
by a later run on the same clouds, when only relockit's result changed.

The same schedule as relockit's defaults: 1 m voxels, normals within 2 m, FPFH within 5 m, mutual
filter, RANSAC (edge-length 0.9 and distance 1.5 m checkers), then point-to-plane ICP at 0.6 / 0.3 /
0.15 m voxels with 2.0 / 0.8 / 0.3 m correspondence distances. Prints times and errors against the
known transform in truth.txt, and relockit's figures from relockit.json beside them.
"""
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d


def errors(t, truth):
    d = np.linalg.inv(truth) @ t
    te = float(np.linalg.norm(t[:3, 3] - truth[:3, 3]))
    re = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    return te, re


def register(src, tgt):
    reg = o3d.pipelines.registration
    t0 = time.perf_counter()

    def features(pc):
        down = pc.voxel_down_sample(1.0)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0, max_nn=30))
        f = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0, max_nn=100))
        return down, f

    sd, sf = features(src)
    td, tf = features(tgt)
    g = reg.registration_ransac_based_on_feature_matching(
        sd, td, sf, tf, True, 1.5,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    t_global = time.perf_counter() - t0
    t1 = time.perf_counter()
    t = g.transformation
    fitness = 0.0
    for voxel, dist, iters in [(0.6, 2.0, 30), (0.3, 0.8, 30), (0.15, 0.3, 40)]:
        s = src.voxel_down_sample(voxel)
        d = tgt.voxel_down_sample(voxel)
        d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(2.5 * voxel, 0.3), max_nn=30))
        r = reg.registration_icp(
            s, d, dist, t, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=iters),
        )
        t = r.transformation
        fitness = r.fitness
    return g.transformation, t, t_global, time.perf_counter() - t1, fitness


def main(folder):
    folder = Path(folder)
    tgt = o3d.io.read_point_cloud(str(folder / "target.ply"))
    o3d.utility.random.seed(1)
    trials = sorted(folder.glob("source_*.ply"))
    tg, ti, ok = [], [], 0
    for k in range(len(trials)):
        src = o3d.io.read_point_cloud(str(folder / f"source_{k}.ply"))
        truth = np.loadtxt(folder / f"truth_{k}.txt")
        g, t, t_global, t_icp, fitness = register(src, tgt)
        tg.append(t_global)
        ti.append(t_icp)
        ge, gr = errors(g, truth)
        te, rerr = errors(t, truth)
        ok += te < 0.1 and rerr < 1.0
        if k == 0:
            first = (ge, gr, te, rerr, fitness, len(src.points))
    ge, gr, te, rerr, fitness, n = first
    print(f"open3d {o3d.__version__} on {n} source / {len(tgt.points)} target points (median of {len(trials)} trials):")
    print(f"  global registration {np.median(tg):.3f} s, ICP {np.median(ti):.3f} s, global + ICP {np.median(np.add(tg, ti)):.3f} s")
    print(f"  trial 0: global error {ge:.3f} m / {gr:.3f} deg; after ICP {te:.5f} m / {rerr:.4f} deg (fitness {fitness:.3f})")
    print(f"  right (< 0.1 m and 1 deg after ICP) in {ok} of {len(trials)} trials")
    ours = folder / "relockit.json"
    if ours.exists():
        o = json.loads(ours.read_text())
        print("relockit on the same clouds:")
        print(f"  global registration {o['global_s']:.3f} s, ICP {o['icp_s']:.3f} s, global + ICP {o['total_s']:.3f} s")
        print(f"  trial 0: global error {o['global_translation_error_m']:.3f} m / {o['global_rotation_error_deg']:.3f} deg; "
              f"after ICP {o['translation_error_m']:.5f} m / {o['rotation_error_deg']:.4f} deg (fitness {o['icp_fitness']:.3f})")
        print(f"  right in {o['successes']} of {o['trials']} trials")


def open3d_on_window(d):
    """Open3D's (translation error, rotation error, seconds) on window `d`, from `open3d.json`
    when that was made from these very clouds (their SHA-1), else registered now and written
    there: a second run over the same export, e.g. after a relockit change, reuses it."""
    digest = hashlib.sha1()
    for name in ("query.ply", "reference.ply", "truth.txt"):
        digest.update((d / name).read_bytes())
    key = f"{digest.hexdigest()} open3d {o3d.__version__}"
    cache = d / "open3d.json"
    if cache.exists():
        c = json.loads(cache.read_text())
        if c.get("key") == key:
            return c["translation_error_m"], c["rotation_error_deg"], c["seconds"]
    src = o3d.io.read_point_cloud(str(d / "query.ply"))
    tgt = o3d.io.read_point_cloud(str(d / "reference.ply"))
    truth = np.loadtxt(d / "truth.txt")
    _, t, t_global, t_icp, _ = register(src, tgt)
    te, rerr = errors(t, truth)
    c = {"key": key, "translation_error_m": te, "rotation_error_deg": rerr, "seconds": t_global + t_icp}
    tmp = cache.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(c))
    tmp.replace(cache)
    return te, rerr, t_global + t_icp


def windows(folder):
    folder = Path(folder)
    dirs = sorted(d for d in folder.glob("window_*") if (d / "truth.txt").exists())
    if not dirs:
        sys.exit(f"{folder}: no window_*/truth.txt (run align-sequences --export-windows on a benchmark with truth)")
    o3d.utility.random.seed(1)
    print(f"open3d {o3d.__version__} against relockit on the {len(dirs)} windows of {folder}:")
    print("| window | frames (ref, query) | Open3D t [m] | Open3D r [deg] | Open3D [s] | relockit t [m] | relockit r [deg] | relockit [s] | relockit path |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    ours_better, o3d_t, our_t, o3d_s, our_s = 0, [], [], [], []
    for d in dirs:
        te, rerr, seconds = open3d_on_window(d)
        o = json.loads((d / "relockit.json").read_text())
        rt = o["translation_error_m"]
        rr = o["rotation_error_deg"]
        rt_v = math.inf if rt is None else rt
        ours_better += rt_v < te
        o3d_t.append(te)
        our_t.append(rt_v)
        o3d_s.append(seconds)
        our_s.append(o["seconds"])
        fmt = lambda v, p: "failed" if v is None else f"{v:.{p}f}"
        print(f"| {d.name} | {o['ref_frame']}, {o['query_frame']} | {te:.3f} | {rerr:.3f} | {seconds:.2f} | "
              f"{fmt(rt, 3)} | {fmt(rr, 3)} | {o['seconds']:.2f} | {o['path']} |")
    stages = [json.loads((d / "relockit.json").read_text()).get("stage_seconds") for d in dirs]
    if all(stages):
        med = lambda f: np.median([f(x) for x in stages])
        print(f"relockit's median seconds per stage: window registration {med(lambda x: x['window']):.3f}, "
              f"local maps {med(lambda x: x['refine']['local_maps']):.3f}, "
              f"their ICP {med(lambda x: x['refine']['icp']):.3f}, "
              f"uniqueness test {med(lambda x: x['refine']['ambiguity']):.3f}, "
              f"recording {med(lambda x: x['log']):.3f}")
    print(f"relockit's translation error is the lower in {ours_better} of {len(dirs)} windows; "
          f"median error Open3D {np.median(o3d_t):.3f} m, relockit {np.median(our_t):.3f} m; "
          f"median time per window Open3D {np.median(o3d_s):.2f} s, relockit {np.median(our_s):.2f} s")


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--windows":
        windows(sys.argv[2])
    else:
        main(sys.argv[1] if len(sys.argv) > 1 else "bench-out/align")
