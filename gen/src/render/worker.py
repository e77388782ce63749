# relockit Mitsuba render worker.
#
# Started by `relockit` (gen/src/render/worker.rs) with the Mitsuba variant as its only argument.
# It speaks JSON lines: one request per line on stdin, one reply per line on stdout.
#
#   {"cmd": "load", "scene": {...}}          a Mitsuba scene dict; any "to_world" given as a list of
#                                              16 numbers (row-major 4x4) becomes a ScalarTransform4f.
#                                              The dict holds exactly one sensor, keyed "sensor".
#   {"cmd": "render", "to_world": [16], "spp": n, "seed": s, "max_depth_m": d,
#    "denoise": null | quality, "path": null | {...}, "rgb_out": path, "depth_out": path}
#                                              moves the sensor (no reload), renders linear RGB
#                                              (float32, H x W x 3) and z-depth (float32, H x W,
#                                              0 = no hit) into raw little-endian files. With
#                                              "denoise", Intel Open Image Denoise's RT filter (CPU,
#                                              HDR) cleans the linear RGB with albedo and shading
#                                              normals from a second, AOV-only pass at the same spp,
#                                              at quality "fast", "balanced" or "high". "path": a
#                                              path-integrator dict used instead of the scene's.
#   {"cmd": "stats"}                          peak resident memory of the worker (KiB)
#   {"cmd": "quit"}
#
# Every reply has "ok"; a failed request replies {"ok": false, "error": "..."} and the worker goes on.
# The film must use the box filter: a sample then lands in its own pixel only, so the parallel
# accumulation is order-independent and the same seed gives the same image (a wider filter splats
# into neighbours from other threads, and float sums then depend on scheduling).
# The denoiser runs with a fixed thread count (OIDN_THREADS, default 2), so a given machine gives the
# same image for the same input.
# Depth is an exact pass: one ray through each pixel centre, z = <hit point - camera centre, optical
# axis> (Mitsuba starts camera rays on the near-clip plane, so the hit distance t is not usable).
import json
import os
import sys
import time
import traceback

# The protocol owns the original stdout; anything else written to stdout (Mitsuba's own log,
# prints from native code) goes to stderr, which relockit keeps in the worker log.
_proto = os.fdopen(os.dup(1), "w", buffering=1)
os.dup2(2, 1)
sys.stdout = sys.stderr


def reply(obj):
    _proto.write(json.dumps(obj) + "\n")
    _proto.flush()


def main():
    variant = sys.argv[1]
    import mitsuba as mi
    import drjit as dr
    import numpy as np

    mi.set_variant(variant)
    reply({"ok": True, "ready": True, "mitsuba": mi.__version__, "drjit": dr.__version__, "variant": variant})

    def convert(node):
        if isinstance(node, dict):
            out = {}
            for key, value in node.items():
                if key == "to_world" and isinstance(value, list):
                    out[key] = mi.ScalarTransform4f(np.array(value, dtype=np.float64).reshape(4, 4))
                else:
                    out[key] = convert(value)
            return out
        return node

    scene = None
    params = None
    denoiser = {}
    integrators = {}

    def denoise(color, aux, quality):
        if "oidn" not in denoiser:
            try:
                import pyoidn
            except Exception as exc:
                raise RuntimeError(
                    f"render.denoise needs the pyoidn package in the worker's Python ({exc}); "
                    "delete relockit's cached venv to have it rebuilt, pip install pyoidn into "
                    "RELOCKIT_PYTHON, or set [render] denoise = false"
                )
            device = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CPU)
            device.set_int("numThreads", int(os.environ.get("OIDN_THREADS", "2")))
            device.commit()
            denoiser.update(oidn=pyoidn, device=device)
        pyoidn = denoiser["oidn"]
        out = np.zeros_like(color)
        # The filter keeps pointers into these arrays until it runs: they must outlive `execute`
        # (temporaries passed inline are freed first, and the filter then reads garbage).
        albedo = np.ascontiguousarray(aux[:, :, 0:3])
        normal = np.ascontiguousarray(aux[:, :, 3:6])
        f = pyoidn.Filter(denoiser["device"], "RT")
        f.set_image(pyoidn.OIDN_IMAGE_COLOR, color, pyoidn.OIDN_FORMAT_FLOAT3)
        f.set_image(pyoidn.OIDN_IMAGE_ALBEDO, albedo, pyoidn.OIDN_FORMAT_FLOAT3)
        f.set_image(pyoidn.OIDN_IMAGE_NORMAL, normal, pyoidn.OIDN_FORMAT_FLOAT3)
        f.set_image(pyoidn.OIDN_IMAGE_OUTPUT, out, pyoidn.OIDN_FORMAT_FLOAT3)
        f.set_bool("hdr", True)
        f.set_int("quality", {"fast": pyoidn.OIDN_QUALITY_FAST, "balanced": pyoidn.OIDN_QUALITY_BALANCED,
                              "high": pyoidn.OIDN_QUALITY_HIGH}[quality])
        f.commit()
        f.execute()
        err = denoiser["device"].get_error()
        f.release()
        if err:
            raise RuntimeError(f"Open Image Denoise: {err}")
        return out
    width = height = 0
    scalar = variant.startswith("scalar")

    def depth_pass(max_depth):
        sensor = scene.sensors()[0]
        to_world = params["sensor.to_world"]
        if scalar:
            fwd = to_world @ mi.ScalarVector3f(0.0, 0.0, 1.0)
            origin = to_world @ mi.ScalarPoint3f(0.0, 0.0, 0.0)
            out = np.zeros((height, width), dtype=np.float32)
            for v in range(height):
                for u in range(width):
                    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((u + 0.5) / width, (v + 0.5) / height), mi.Point2f(0.5, 0.5))
                    si = scene.ray_intersect(ray)
                    if si.is_valid():
                        z = dr.dot(si.p - origin, fwd)
                        if z < max_depth:
                            out[v, u] = z
            return out
        idx = dr.arange(mi.UInt32, width * height)
        u = mi.Float(idx % width) + 0.5
        v = mi.Float(idx // width) + 0.5
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(u / width, v / height), mi.Point2f(0.5, 0.5))
        si = scene.ray_intersect(ray)
        fwd = mi.Transform4f(to_world) @ mi.Vector3f(0.0, 0.0, 1.0)
        origin = mi.Transform4f(to_world) @ mi.Point3f(0.0, 0.0, 0.0)
        z = dr.dot(si.p - origin, fwd)
        z = dr.select(si.is_valid() & (z < max_depth), z, 0.0)
        return np.array(z, dtype=np.float32).reshape(height, width)

    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        try:
            req = json.loads(line)
            cmd = req.get("cmd")
            if cmd == "quit":
                reply({"ok": True})
                return
            if cmd == "stats":
                import resource

                reply({"ok": True, "max_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss})
            elif cmd == "load":
                t0 = time.perf_counter()
                scene = mi.load_dict(convert(req["scene"]))
                params = mi.traverse(scene)
                size = scene.sensors()[0].film().size()
                width, height = int(size[0]), int(size[1])
                reply({"ok": True, "load_s": time.perf_counter() - t0})
            elif cmd == "render":
                if scene is None:
                    raise RuntimeError("render before load")
                t0 = time.perf_counter()
                params["sensor.to_world"] = mi.ScalarTransform4f(np.array(req["to_world"], dtype=np.float64).reshape(4, 4))
                params.update()
                spp = int(req["spp"])
                seed = int(req["seed"])
                path = req.get("path")
                if path:
                    # Another path tracer than the scene's (relockit bench render's reference).
                    key = json.dumps(path, sort_keys=True)
                    if key not in integrators:
                        integrators[key] = mi.load_dict(path)
                    img = mi.render(scene, integrator=integrators[key], seed=seed & 0x7FFFFFFF, spp=spp)
                else:
                    img = mi.render(scene, seed=seed & 0x7FFFFFFF, spp=spp)
                rgb = np.ascontiguousarray(np.array(img, dtype=np.float32)[:, :, :3])
                if req.get("denoise"):
                    # Albedo and normals only (no path tracing): cheap, and its own seed stream.
                    if "aux" not in denoiser:
                        denoiser["aux"] = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal"})
                    aux = mi.render(scene, integrator=denoiser["aux"], seed=(seed ^ 0x5BD1E995) & 0x7FFFFFFF, spp=spp)
                    rgb = denoise(rgb, np.array(aux, dtype=np.float32), req["denoise"])
                depth = depth_pass(float(req["max_depth_m"]))
                # Plain file writes (not numpy's tofile, whose short-write error hides the cause):
                # a full disk is reported as "No space left on device" with the file.
                for arr, path in ((rgb, req["rgb_out"]), (depth, req["depth_out"])):
                    with open(path, "wb") as f:
                        f.write(arr.astype("<f4").tobytes())
                reply({"ok": True, "render_s": time.perf_counter() - t0, "width": width, "height": height})
            else:
                raise RuntimeError(f"unknown command {cmd!r}")
        except Exception as exc:  # reported to relockit, which fails the job with this message
            reply({"ok": False, "error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()})


if __name__ == "__main__":
    main()
