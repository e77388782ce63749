//! Oxford RobotCar sequences, as the dataset's public SDK documents them, into relockit's generic
//! sequence format (see README), so that `align-sequences` runs on real drives; and the reverse
//! (`export`), which writes a synthetic drive in RobotCar's layout for the round-trip tests.
//!
//! The RobotCar side (one drive folder):
//!
//! ```text
//! lms_front/<timestamp>.bin     a 2D scan: float64 triples (x, y, reflectance) in the laser frame
//! lms_front.timestamps          `<timestamp> <chunk>` per scan (else the .bin names, sorted)
//! vo/vo.csv                     source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw:
//!                               the pose of the source frame in the destination frame, a row per
//!                               frame, each row's destination = the previous row's source
//! stereo/centre/<timestamp>.png Bayer (GBRG) images of the centre stereo camera
//! stereo.timestamps             `<timestamp> <chunk>` per stereo frame (optional)
//! extrinsics/lms_front.txt      `x y z roll pitch yaw` of the laser in the vehicle frame
//! extrinsics/stereo.txt         `x y z roll pitch yaw` of the stereo camera in the vehicle frame
//! ```
//!
//! Timestamps are UNIX microseconds; rotations are `Rz(yaw) Ry(pitch) Rx(roll)` (the SDK's
//! `build_se3_transform`). VO poses are those of the stereo camera, so the imported sequence's
//! vehicle frame is the stereo camera's: `odometry.txt` is `odom_from_stereo` and
//! `vehicle_from_lidar.txt` is `stereo_from_lms = vehicle_from_stereo^-1 vehicle_from_lms`.
//! Written: `scans/NNNNNN.ply` (z = 0, intensity = reflectance, ring 0), `timestamps.txt`
//! (seconds since the first scan), `odometry.txt`, `vehicle_from_lidar.txt`, and the demosaiced
//! `images/NNNNNN.png` with `image_timestamps.txt`.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion};
use relockit_core::atomic;
use relockit_core::pointcloud::{PointCloud, read_ply_cloud, write_ply_cloud};
use relockit_core::pose_io::{StampedPose, read_tum, write_tum};

use crate::{AlignError, Result};

fn input(path: &Path, msg: impl std::fmt::Display) -> AlignError {
    AlignError::Input(format!("{}: {msg}", path.display()))
}

/// `[R(rpy) | xyz]` as the SDK builds it.
pub fn se3_from_xyzrpy(v: &[f64; 6]) -> Isometry3<f64> {
    let r = Rotation3::from_euler_angles(v[3], v[4], v[5]);
    Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

pub fn xyzrpy_from_se3(t: &Isometry3<f64>) -> [f64; 6] {
    let (r, p, y) = t.rotation.euler_angles();
    let v = t.translation.vector;
    [v.x, v.y, v.z, r, p, y]
}

/// Reads an extrinsics file (`x y z roll pitch yaw`).
pub fn read_extrinsics(path: &Path) -> Result<Isometry3<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        input(
            path,
            format!("{e} (RobotCar's extrinsics come with its SDK: copy its extrinsics/ folder into the drive or pass --extrinsics)"),
        )
    })?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(str::parse)
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| input(path, format!("{e}: expected 'x y z roll pitch yaw'")))?;
    if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
        return Err(input(path, "expected six numbers 'x y z roll pitch yaw'"));
    }
    Ok(se3_from_xyzrpy(&[v[0], v[1], v[2], v[3], v[4], v[5]]))
}

/// A 2D LMS scan: `(x, y, reflectance)` per point.
pub fn read_lms(path: &Path) -> Result<Vec<[f64; 3]>> {
    let bytes = std::fs::read(path).map_err(|e| input(path, e))?;
    if bytes.len() % 24 != 0 {
        return Err(input(
            path,
            format!(
                "{} bytes is not a whole number of (x, y, reflectance) float64 triples: truncated?",
                bytes.len()
            ),
        ));
    }
    let vals: Vec<f64> = bytes
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect();
    let pts: Vec<[f64; 3]> = vals.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    if let Some(i) = pts.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(input(path, format!("point {i} is not finite")));
    }
    Ok(pts)
}

/// `odom_from_source` per frame from `vo.csv` (the first destination frame is the origin), with
/// timestamps in microseconds. A row whose destination is not the previous row's source is a gap.
pub fn read_vo(path: &Path) -> Result<Vec<(i64, Isometry3<f64>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| input(path, e))?;
    let mut out: Vec<(i64, Isometry3<f64>)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || (i == 0 && l.starts_with("source_timestamp")) {
            continue;
        }
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        let bad = || {
            input(
                path,
                format!(
                    "line {}: expected source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw",
                    i + 1
                ),
            )
        };
        if f.len() != 8 {
            return Err(bad());
        }
        let src: i64 = f[0].parse().map_err(|_| bad())?;
        let dst: i64 = f[1].parse().map_err(|_| bad())?;
        let mut v = [0.0f64; 6];
        for (k, s) in f[2..].iter().enumerate() {
            v[k] = s.parse().map_err(|_| bad())?;
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(input(
                path,
                format!("line {}: a value is not finite", i + 1),
            ));
        }
        let rel = se3_from_xyzrpy(&v);
        match out.last() {
            None => {
                out.push((dst, Isometry3::identity()));
                out.push((src, rel));
            }
            Some(&(last_t, last_pose)) => {
                if dst != last_t {
                    return Err(input(
                        path,
                        format!(
                            "line {}: a gap in the visual odometry: this row starts at {dst}, the previous one ended at {last_t}",
                            i + 1
                        ),
                    ));
                }
                if src <= last_t {
                    return Err(input(
                        path,
                        format!(
                            "line {}: timestamps must increase ({src} after {last_t})",
                            i + 1
                        ),
                    ));
                }
                out.push((src, last_pose * rel));
            }
        }
    }
    if out.len() < 2 {
        return Err(input(path, "no visual odometry rows"));
    }
    Ok(out)
}

/// `<timestamp> <chunk>` lines, else the `<timestamp>.<ext>` names in `dir`, sorted.
fn timestamps(file: &Path, dir: &Path, ext: &str) -> Result<Vec<i64>> {
    if let Ok(text) = std::fs::read_to_string(file) {
        return text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                l.split_whitespace()
                    .next()
                    .and_then(|t| t.parse().ok())
                    .ok_or_else(|| {
                        input(
                            file,
                            format!("line {}: expected '<timestamp> <chunk>'", i + 1),
                        )
                    })
            })
            .collect();
    }
    let rd = std::fs::read_dir(dir).map_err(|e| input(dir, e))?;
    let mut v: Vec<i64> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.strip_suffix(ext)?.parse().ok()
        })
        .collect();
    v.sort_unstable();
    Ok(v)
}

/// Bilinear demosaicing of a GBRG Bayer image (RobotCar's stereo cameras).
pub fn demosaic_gbrg(raw: &image::GrayImage) -> image::RgbImage {
    let (w, h) = raw.dimensions();
    // Colour of a site in a GBRG pattern: row 0 = G B G B ..., row 1 = R G R G ...
    let colour = |x: u32, y: u32| -> usize {
        match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 1,
            (0, 1) => 2,
            _ => 0,
        }
    };
    let at = |x: i64, y: i64| -> f64 {
        let xc = x.clamp(0, i64::from(w) - 1) as u32;
        let yc = y.clamp(0, i64::from(h) - 1) as u32;
        f64::from(raw.get_pixel(xc, yc)[0])
    };
    let mut out = image::RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let mut rgb = [0.0f64; 3];
            let mut n = [0.0f64; 3];
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (xx, yy) = (i64::from(x) + dx, i64::from(y) + dy);
                    if xx < 0 || yy < 0 || xx >= i64::from(w) || yy >= i64::from(h) {
                        continue;
                    }
                    let c = colour(xx as u32, yy as u32);
                    // The site itself gives its own colour exactly.
                    let wgt = if dx == 0 && dy == 0 { 1e3 } else { 1.0 };
                    rgb[c] += wgt * at(xx, yy);
                    n[c] += wgt;
                }
            }
            let px = out.get_pixel_mut(x, y);
            for c in 0..3 {
                px[c] = if n[c] > 0.0 {
                    (rgb[c] / n[c]).round().clamp(0.0, 255.0) as u8
                } else {
                    0
                };
            }
        }
    }
    out
}

/// Mosaics an RGB image into GBRG (for `export`).
pub fn mosaic_gbrg(rgb: &image::RgbImage) -> image::GrayImage {
    image::GrayImage::from_fn(rgb.width(), rgb.height(), |x, y| {
        let c = match (y % 2, x % 2) {
            (0, 0) | (1, 1) => 1,
            (0, 1) => 2,
            _ => 0,
        };
        image::Luma([rgb.get_pixel(x, y)[c]])
    })
}

/// What `import` wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ImportSummary {
    pub out: PathBuf,
    pub scans: usize,
    pub odometry_poses: usize,
    pub images: usize,
    /// Scans outside the visual odometry's time span (not imported).
    pub scans_outside_odometry: usize,
}

fn stamped(t_us: i64, t0: i64, pose: Isometry3<f64>) -> StampedPose {
    StampedPose {
        timestamp: (t_us - t0) as f64 * 1e-6,
        pose,
    }
}

/// Imports a RobotCar drive `dir` (laser `lidar`, e.g. `lms_front`) into `out` (generic format).
/// `extrinsics`: the SDK's extrinsics folder (default `dir/extrinsics`); `max_images` caps the
/// demosaiced images written (`None`: all, `Some(0)`: none).
pub fn import(
    dir: &Path,
    lidar: &str,
    extrinsics: Option<&Path>,
    out: &Path,
    max_images: Option<usize>,
) -> Result<ImportSummary> {
    let ext_dir = extrinsics.map_or_else(|| dir.join("extrinsics"), Path::to_path_buf);
    let vehicle_from_lms = read_extrinsics(&ext_dir.join(format!("{lidar}.txt")))?;
    let vehicle_from_stereo = read_extrinsics(&ext_dir.join("stereo.txt"))?;
    let vo = read_vo(&dir.join("vo").join("vo.csv"))?;
    let scan_dir = dir.join(lidar);
    let scan_times = timestamps(&dir.join(format!("{lidar}.timestamps")), &scan_dir, ".bin")?;
    let (vo_first, vo_last) = (vo[0].0, vo[vo.len() - 1].0);
    let inside: Vec<i64> = scan_times
        .iter()
        .copied()
        .filter(|t| (vo_first..=vo_last).contains(t))
        .collect();
    if inside.is_empty() {
        return Err(input(
            &scan_dir,
            format!(
                "no scan within the visual odometry's span {vo_first}..{vo_last} ({} scans)",
                scan_times.len()
            ),
        ));
    }
    let t0 = inside[0];
    std::fs::create_dir_all(out.join("scans")).map_err(|e| input(out, e))?;
    let mut stamps = String::from("# index timestamp_s (seconds since the first scan)\n");
    for (k, t) in inside.iter().enumerate() {
        let path = scan_dir.join(format!("{t}.bin"));
        let pts = read_lms(&path)?;
        let mut cloud = PointCloud::default();
        for p in pts {
            cloud.push([p[0] as f32, p[1] as f32, 0.0], p[2] as f32, 0);
        }
        write_ply_cloud(&out.join("scans").join(format!("{k:06}.ply")), &cloud)?;
        stamps.push_str(&format!("{k} {:.6}\n", (t - t0) as f64 * 1e-6));
    }
    atomic::write_bytes(&out.join("timestamps.txt"), stamps.as_bytes())?;
    let odom: Vec<StampedPose> = vo.iter().map(|(t, p)| stamped(*t, t0, *p)).collect();
    write_tum(&out.join("odometry.txt"), &odom)?;
    let stereo_from_lms = vehicle_from_stereo.inverse() * vehicle_from_lms;
    let q = stereo_from_lms.rotation.coords;
    let t = stereo_from_lms.translation.vector;
    atomic::write_bytes(
        &out.join("vehicle_from_lidar.txt"),
        format!(
            "# tx ty tz qx qy qz qw (the vehicle frame is the stereo camera's)\n{} {} {} {} {} {} {}\n",
            t.x, t.y, t.z, q.x, q.y, q.z, q.w
        )
        .as_bytes(),
    )?;
    let img_dir = dir.join("stereo").join("centre");
    let mut images = 0;
    if img_dir.is_dir() && max_images != Some(0) {
        let times = timestamps(&dir.join("stereo.timestamps"), &img_dir, ".png")?;
        let mut list = String::from("# index timestamp_s (seconds since the first scan)\n");
        std::fs::create_dir_all(out.join("images")).map_err(|e| input(out, e))?;
        for t in times.iter().take(max_images.unwrap_or(usize::MAX)) {
            let path = img_dir.join(format!("{t}.png"));
            let raw = image::open(&path)
                .map_err(|e| input(&path, format!("not a readable PNG: {e}")))?
                .to_luma8();
            let rgb = demosaic_gbrg(&raw);
            relockit_core::image_io::write_rgb_png(
                &out.join("images").join(format!("{images:06}.png")),
                &rgb,
            )?;
            list.push_str(&format!("{images} {:.6}\n", (t - t0) as f64 * 1e-6));
            images += 1;
        }
        atomic::write_bytes(&out.join("image_timestamps.txt"), list.as_bytes())?;
    }
    Ok(ImportSummary {
        out: out.to_path_buf(),
        scans: inside.len(),
        odometry_poses: odom.len(),
        images,
        scans_outside_odometry: scan_times.len() - inside.len(),
    })
}

/// Writes a drive in the generic format (2D scans with z = 0 in the lidar frame; images
/// optional, `(seconds, image)`) as a RobotCar folder: the reverse of [`import`], for tests.
/// `vehicle_from_lms` must be the drive's `vehicle_from_lidar`; `vehicle_from_stereo` places the
/// camera whose motion the VO reports. `t0_us` is the UNIX time of second 0.
pub fn export(
    generic: &Path,
    vehicle_from_lms: &Isometry3<f64>,
    vehicle_from_stereo: &Isometry3<f64>,
    images: &[(f64, image::RgbImage)],
    out: &Path,
    t0_us: i64,
) -> Result<()> {
    let us = |s: f64| t0_us + (s * 1e6).round() as i64;
    let odom = read_tum(&generic.join("odometry.txt"))?;
    let times = crate::accumulate::read_timestamps(&generic.join("timestamps.txt"))?;
    let lms = out.join("lms_front");
    std::fs::create_dir_all(&lms).map_err(|e| input(&lms, e))?;
    let mut list = String::new();
    for (k, t) in times.iter().enumerate() {
        let cloud = read_ply_cloud(&generic.join("scans").join(format!("{k:06}.ply")))?;
        let mut bytes = Vec::with_capacity(cloud.len() * 24);
        for (p, i) in cloud.points.iter().zip(&cloud.intensity) {
            for v in [f64::from(p[0]), f64::from(p[1]), f64::from(*i)] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        atomic::write_bytes(&lms.join(format!("{}.bin", us(*t))), &bytes)?;
        list.push_str(&format!("{} 1\n", us(*t)));
    }
    atomic::write_bytes(&out.join("lms_front.timestamps"), list.as_bytes())?;
    let mut csv = String::from("source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n");
    // VO is the stereo camera's motion: odom_from_stereo = odom_from_vehicle * vehicle_from_stereo.
    for w in odom.windows(2) {
        let rel = (w[0].pose * vehicle_from_stereo).inverse() * (w[1].pose * vehicle_from_stereo);
        let v = xyzrpy_from_se3(&rel);
        csv.push_str(&format!(
            "{},{},{:.9},{:.9},{:.9},{:.12},{:.12},{:.12}\n",
            us(w[1].timestamp),
            us(w[0].timestamp),
            v[0],
            v[1],
            v[2],
            v[3],
            v[4],
            v[5]
        ));
    }
    atomic::write_bytes(&out.join("vo").join("vo.csv"), csv.as_bytes())?;
    for (name, t) in [
        ("lms_front", vehicle_from_lms),
        ("stereo", vehicle_from_stereo),
    ] {
        let v = xyzrpy_from_se3(t);
        atomic::write_bytes(
            &out.join("extrinsics").join(format!("{name}.txt")),
            format!(
                "{:.9} {:.9} {:.9} {:.12} {:.12} {:.12}\n",
                v[0], v[1], v[2], v[3], v[4], v[5]
            )
            .as_bytes(),
        )?;
    }
    let cam = out.join("stereo").join("centre");
    let mut list = String::new();
    for (t, img) in images {
        let raw = mosaic_gbrg(img);
        let mut png = Vec::new();
        image::DynamicImage::ImageLuma8(raw)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .map_err(|e| input(&cam, e))?;
        atomic::write_bytes(&cam.join(format!("{}.png", us(*t))), &png)?;
        list.push_str(&format!("{} 1\n", us(*t)));
    }
    if !images.is_empty() {
        atomic::write_bytes(&out.join("stereo.timestamps"), list.as_bytes())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn vo_rows_chain_as_the_sdk_does() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("vo.csv");
        // Two steps: 1 m forward then a quarter turn left, then 1 m forward (now along +y).
        std::fs::write(
            &p,
            format!(
                "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n2000,1000,1,0,0,0,0,{}\n3000,2000,1,0,0,0,0,0\n",
                std::f64::consts::FRAC_PI_2
            ),
        )
        .expect("write");
        let vo = read_vo(&p).expect("vo");
        assert_eq!(
            vo.iter().map(|v| v.0).collect::<Vec<_>>(),
            [1000, 2000, 3000]
        );
        let end = vo[2].1.translation.vector;
        assert!((end - Vector3::new(1.0, 1.0, 0.0)).norm() < 1e-12, "{end}");
        // A gap between rows is named with its line.
        std::fs::write(
            &p,
            "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n2000,1000,1,0,0,0,0,0\n4000,3000,1,0,0,0,0,0\n",
        )
        .expect("write");
        let e = read_vo(&p).expect_err("gap").to_string();
        assert!(
            e.contains("vo.csv") && e.contains("line 3") && e.contains("gap"),
            "{e}"
        );
    }

    #[test]
    fn xyzrpy_round_trips_and_matches_the_sdk_order() {
        let v = [1.0, -2.0, 0.5, 0.1, -0.2, 2.5];
        let t = se3_from_xyzrpy(&v);
        let back = xyzrpy_from_se3(&t);
        for (a, b) in v.iter().zip(back) {
            assert!((a - b).abs() < 1e-12);
        }
        // Rz(yaw) Ry(pitch) Rx(roll), as relockit's own camera mounts.
        let r =
            relockit_core::pose::from_translation_ypr(Vector3::new(1.0, -2.0, 0.5), 2.5, -0.2, 0.1);
        assert!(r.rotation.angle_to(&t.rotation) < 1e-12);
    }

    #[test]
    fn demosaicing_a_mosaiced_flat_image_gives_it_back() {
        let rgb = image::RgbImage::from_pixel(8, 6, image::Rgb([200, 90, 30]));
        let back = demosaic_gbrg(&mosaic_gbrg(&rgb));
        assert!(back.pixels().all(|p| p.0 == [200, 90, 30]));
    }
}
