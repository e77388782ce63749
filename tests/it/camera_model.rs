//! Pins the Mitsuba camera conversion and the depth pass against known truth:
//! emissive markers at known 3D points land on the pixels `core`'s projection predicts, and the
//! rendered z-depth agrees with an independent parry3d ray cast against the exported meshes.

use crate::common;

use nalgebra::Point2;
use relockit_core::dataset::Dataset;
use relockit_gen::config::load_scene;
use relockit_gen::plan::build_plan;

/// Where the markers go: (camera index, target pixel, z-depth in metres).
const TARGETS: [(usize, [f64; 2], f64); 5] = [
    (0, [41.3, 37.8], 3.0),
    (0, [118.6, 80.2], 3.5),
    (0, [80.0, 20.4], 2.6),
    (1, [30.5, 88.1], 2.8),
    (1, [130.2, 25.7], 3.2),
];
const W: u32 = 160;
const H: u32 = 120;

fn dark_scene(markers: &str) -> String {
    let top = format!(
        "weathers = [\"dark\"]\n{markers}\n[weather_defs.dark]\ndescription = \"no light but the markers\"\nsun_irradiance = [0.0, 0.0, 0.0]\nsky_radiance = [0.0, 0.0, 0.0]\n"
    );
    common::tiny_scene(&top, W, H, 32, 2.0)
}

/// Linear intensity of an sRGB byte.
fn linear(v: u8) -> f64 {
    let c = f64::from(v) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Intensity-weighted centroids of the bright blobs (4-connected) of a gray image.
fn blobs(img: &image::RgbImage) -> Vec<[f64; 2]> {
    let (w, h) = img.dimensions();
    let val = |x: u32, y: u32| linear(img.get_pixel(x, y).0[0]);
    let mut seen = vec![false; (w * h) as usize];
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if seen[(y * w + x) as usize] || val(x, y) < 0.02 {
                continue;
            }
            let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
            let mut stack = vec![(x, y)];
            seen[(y * w + x) as usize] = true;
            while let Some((px, py)) = stack.pop() {
                let v = val(px, py);
                sx += v * f64::from(px);
                sy += v * f64::from(py);
                sw += v;
                let nbrs = [
                    (px.wrapping_sub(1), py),
                    (px + 1, py),
                    (px, py.wrapping_sub(1)),
                    (px, py + 1),
                ];
                for (nx, ny) in nbrs {
                    if nx < w && ny < h && !seen[(ny * w + nx) as usize] && val(nx, ny) >= 0.005 {
                        seen[(ny * w + nx) as usize] = true;
                        stack.push((nx, ny));
                    }
                }
            }
            out.push([sx / sw, sy / sw]);
        }
    }
    out
}

#[test]
fn markers_land_on_projected_pixels_and_depth_matches_ray_casting() {
    let dir = tempfile::tempdir().expect("tempdir");
    // First the plan without markers: the poses do not depend on them.
    let scene_path = common::write_scene(dir.path(), &dark_scene(""));
    let scene = load_scene(&scene_path).expect("scene");
    let plan = build_plan(&scene, &[]).expect("plan");
    let world_from_vehicle = plan.sequences[0].poses[0];
    let mut markers = String::new();
    let mut points = Vec::new();
    for (cam, uv, z) in TARGETS {
        let rc = &plan.rig.cameras[cam];
        let p_cam = rc.intrinsics.unproject(&Point2::new(uv[0], uv[1]), z);
        let p = world_from_vehicle * rc.vehicle_from_cam * p_cam;
        points.push(p);
        markers.push_str(&format!(
            "[[markers]]\nposition_m = [{}, {}, {}]\nradius_m = 0.1\nradiance = [0.8, 0.8, 0.8]\n",
            p.x, p.y, p.z
        ));
    }
    let scene_path = common::write_scene(dir.path(), &dark_scene(&markers));
    let out = dir.path().join("bench");
    // Frame 0 of both cameras.
    common::assert_ok(&common::generate(&scene_path, &out, &["--max-images", "2"]));

    let ds = Dataset::open(&out).expect("dataset");
    let seq = &ds.manifest.sequences[0].name;
    let poses = ds.poses(seq).expect("poses");
    let mut checked = 0;
    let mut worst_px = 0.0f64;
    for (ci, cam) in ds.manifest.rig().cameras.iter().enumerate() {
        let img = ds.rgb(seq, &cam.name, 0).expect("rgb");
        let found = blobs(&img);
        let cam_from_world = (poses[0].pose * cam.vehicle_from_cam).inverse();
        let mut expected = Vec::new();
        for p in &points {
            let Some(uv) = cam.intrinsics.project(&(cam_from_world * p)) else {
                continue;
            };
            if uv.x > 4.0 && uv.y > 4.0 && uv.x < f64::from(W) - 5.0 && uv.y < f64::from(H) - 5.0 {
                expected.push(uv);
            }
        }
        assert!(
            expected.len() >= TARGETS.iter().filter(|t| t.0 == ci).count(),
            "camera {}: markers placed for it must project into it",
            cam.name
        );
        for uv in &expected {
            let nearest = found
                .iter()
                .map(|b| ((b[0] - uv.x).powi(2) + (b[1] - uv.y).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest <= 0.5,
                "camera {}: marker expected at ({:.2}, {:.2}), nearest blob {nearest:.3} px away; blobs: {found:?}",
                cam.name,
                uv.x,
                uv.y
            );
            checked += 1;
            worst_px = worst_px.max(nearest);
        }
        for b in &found {
            let near = expected
                .iter()
                .any(|uv| ((b[0] - uv.x).powi(2) + (b[1] - uv.y).powi(2)).sqrt() < 3.0);
            let at_border =
                b[0] < 5.0 || b[1] < 5.0 || b[0] > f64::from(W) - 6.0 || b[1] > f64::from(H) - 6.0;
            assert!(
                near || at_border,
                "camera {}: a blob at {b:?} where no marker projects",
                cam.name
            );
        }
    }
    assert!(checked >= TARGETS.len());
    eprintln!("{checked} markers, worst distance to the projected pixel {worst_px:.3} px");

    // Depth: the rendered exact pass against parry3d on the exported PLY meshes.
    let caster = common::scene_raycaster(&ds);
    let quant = 0.5 / ds.manifest.depth_scale;
    for cam in &ds.manifest.rig().cameras {
        let k = cam.intrinsics;
        let depth = ds.depth(seq, &cam.name, 0).expect("depth");
        let world_from_cam = poses[0].pose * cam.vehicle_from_cam;
        let cast = caster.depth_image(&k, &world_from_cam, ds.manifest.max_depth_m);
        let (w, h) = (k.width as usize, k.height as usize);
        let (mut compared, mut sky, mut interior, mut worst) = (0, 0, 0, 0.0f64);
        for v in 1..h - 1 {
            for u in 1..w - 1 {
                let z = f64::from(cast[v * w + u]);
                let nb = [
                    cast[v * w + u - 1],
                    cast[v * w + u + 1],
                    cast[(v - 1) * w + u],
                    cast[(v + 1) * w + u],
                ];
                let smooth = nb
                    .iter()
                    .all(|n| (f64::from(*n) - z).abs() < 0.02 + 0.02 * z);
                if !smooth {
                    continue;
                }
                interior += 1;
                let r = f64::from(depth.at(u as u32, v as u32));
                if z == 0.0 {
                    assert_eq!(
                        r, 0.0,
                        "{} ({u}, {v}): sky in the ray cast, {r} m rendered",
                        cam.name
                    );
                    sky += 1;
                    continue;
                }
                let err = (r - z).abs();
                worst = worst.max(err);
                assert!(
                    err <= quant + 1e-4 * z,
                    "{} pixel ({u}, {v}): rendered depth {r:.4} m, ray cast {z:.4} m",
                    cam.name
                );
                compared += 1;
            }
        }
        assert!(
            compared > w * h / 4 && interior > w * h / 2,
            "{}: only {compared} surface and {sky} sky pixels of {interior} smooth ones compared",
            cam.name
        );
        eprintln!(
            "{}: {compared} surface + {sky} sky pixels, worst depth error {worst:.5} m",
            cam.name
        );
    }
}
