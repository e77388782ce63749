//! SE(3) helpers on `Isometry3<f64>`: construction from angles, mounting of cameras, checks, errors
//! between poses, and a readable serde form.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform `a_from_b`.
pub type Pose = Isometry3<f64>;

/// `Rz(yaw) * Ry(pitch) * Rx(roll)` with `translation`, angles in radians (z-up frames: yaw turns
/// left, positive pitch about +y tips the x axis down, roll about +x).
pub fn from_translation_ypr(translation: Vector3<f64>, yaw: f64, pitch: f64, roll: f64) -> Pose {
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
    Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// `vehicle_from_cam` of a camera mounted at `position` (vehicle frame, x forward, y left, z up),
/// looking `yaw_deg` to the left of forward, `pitch_deg` up, and rolled `roll_deg` clockwise about its
/// optical axis as seen from behind the camera.
///
/// At zero angles the camera's z axis is the vehicle's x, its x axis the vehicle's -y (right) and its
/// y axis the vehicle's -z (down).
pub fn camera_mount(position: Vector3<f64>, yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Pose {
    let cam_axes_in_vehicle = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let r0 = Rotation3::from_matrix_unchecked(cam_axes_in_vehicle);
    let look = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::y_axis(), -pitch_deg.to_radians());
    let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), roll_deg.to_radians());
    let r = look * r0 * roll;
    Isometry3::from_parts(
        Translation3::from(position),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Whether every number of the pose is finite.
pub fn is_finite(pose: &Pose) -> bool {
    pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite())
}

/// The 4x4 homogeneous matrix in row-major order.
pub fn to_row_major(pose: &Pose) -> [f64; 16] {
    let m = pose.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// The top three rows of the 4x4 matrix, row-major (KITTI order: r00 r01 r02 tx r10 ... tz).
pub fn to_3x4_row_major(pose: &Pose) -> [f64; 12] {
    let m = to_row_major(pose);
    std::array::from_fn(|i| m[i])
}

/// The pose of a row-major 3x4 matrix `[R | t]`, checked: finite numbers, an orthonormal
/// right-handed rotation (to 1e-4).
pub fn from_3x4_row_major(v: &[f64; 12]) -> Result<Pose, String> {
    if v.iter().any(|x| !x.is_finite()) {
        return Err("pose has a non-finite number".into());
    }
    let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if ortho > 1e-4 || r.determinant() < 0.0 {
        return Err(format!(
            "rotation is not orthonormal (|R^T R - I| = {ortho:.2e}, det {:.4})",
            r.determinant()
        ));
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(
        Translation3::from(Vector3::new(v[3], v[7], v[11])),
        rot,
    ))
}

/// Translation distance between two poses of the same frame, metres.
pub fn translation_error(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// Rotation angle between two poses, degrees.
pub fn rotation_error_deg(a: &Pose, b: &Pose) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// The serde form of a pose: `{ "translation": [x, y, z], "quaternion_xyzw": [x, y, z, w] }`.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct PoseRecord {
    pub translation: [f64; 3],
    pub quaternion_xyzw: [f64; 4],
}

impl From<&Pose> for PoseRecord {
    fn from(p: &Pose) -> Self {
        let t = p.translation.vector;
        let q = p.rotation.coords;
        PoseRecord {
            translation: [t.x, t.y, t.z],
            quaternion_xyzw: [q.x, q.y, q.z, q.w],
        }
    }
}

impl PoseRecord {
    /// The pose, or `None` if a number is not finite or the quaternion is degenerate.
    pub fn to_pose(&self) -> Option<Pose> {
        let [x, y, z, w] = self.quaternion_xyzw;
        let q = nalgebra::Quaternion::new(w, x, y, z);
        let t = Vector3::from(self.translation);
        if !(q.coords.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite()))
            || q.norm() < 1e-9
        {
            return None;
        }
        Some(Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_quaternion(q),
        ))
    }
}

/// `#[serde(with = "relockit_core::pose::serde_pose")]` for `Pose` fields.
pub mod serde_pose {
    use super::*;

    pub fn serialize<S: serde::Serializer>(pose: &Pose, s: S) -> Result<S::Ok, S::Error> {
        PoseRecord::from(pose).serialize(s)
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Pose, D::Error> {
        let rec = PoseRecord::deserialize(d)?;
        rec.to_pose().ok_or_else(|| {
            serde::de::Error::custom("pose has a non-finite number or a zero quaternion")
        })
    }
}

/// The rigid transform that best maps `src` onto `dst` in the least-squares sense (Kabsch); `None`
/// for fewer than three pairs or lengths that differ.
pub fn kabsch(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Pose> {
    if src.len() < 3 || src.len() != dst.len() {
        return None;
    }
    let n = src.len() as f64;
    let cs = src.iter().sum::<Vector3<f64>>() / n;
    let cd = dst.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (s - cs) * (d - cd).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut v = vt.transpose();
    if (v * u.transpose()).determinant() < 0.0 {
        let mut c = v.column_mut(2);
        c *= -1.0;
    }
    let r = v * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cd - rot * cs;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn kabsch_recovers_a_rigid_transform() {
        let t = Isometry3::new(Vector3::new(1.0, 2.0, -3.0), Vector3::new(0.2, -0.4, 1.0));
        let src: Vec<_> = (0..10)
            .map(|i| Vector3::new(i as f64, (i * i) as f64 * 0.1, (i % 3) as f64))
            .collect();
        let dst: Vec<_> = src.iter().map(|p| (t * Point3::from(*p)).coords).collect();
        let k = kabsch(&src, &dst).expect("solvable");
        assert!(translation_error(&k, &t) < 1e-9 && rotation_error_deg(&k, &t) < 1e-7);
        assert!(kabsch(&src[..2], &dst[..2]).is_none());
    }

    #[test]
    fn forward_camera_axes() {
        let m = camera_mount(Vector3::new(1.0, 0.0, 1.5), 0.0, 0.0, 0.0);
        // A point 10 m ahead of the vehicle lies on the camera's optical axis.
        let p_cam = m.inverse() * Point3::new(11.0, 0.0, 1.5);
        assert!((p_cam - Point3::new(0.0, 0.0, 10.0)).norm() < 1e-12);
        // A point to the vehicle's left is at negative camera x; above is at negative camera y.
        let left = m.inverse() * Point3::new(11.0, 1.0, 1.5);
        assert!(left.x < 0.0);
        let up = m.inverse() * Point3::new(11.0, 0.0, 2.5);
        assert!(up.y < 0.0);
    }

    #[test]
    fn yaw_and_pitch_turn_the_optical_axis() {
        let left = camera_mount(Vector3::zeros(), 90.0, 0.0, 0.0);
        let axis = left.rotation * Vector3::z();
        assert!((axis - Vector3::y()).norm() < 1e-12, "{axis}");
        let up = camera_mount(Vector3::zeros(), 0.0, 30.0, 0.0);
        let axis = up.rotation * Vector3::z();
        assert!(axis.z > 0.49 && axis.z < 0.51, "{axis}");
    }

    #[test]
    fn record_round_trip_and_nan_rejected() {
        let p = from_translation_ypr(Vector3::new(1.0, 2.0, 3.0), 0.3, -0.1, 0.05);
        let back = PoseRecord::from(&p).to_pose().expect("valid");
        assert!(translation_error(&p, &back) < 1e-12 && rotation_error_deg(&p, &back) < 1e-9);
        let bad = PoseRecord {
            translation: [f64::NAN, 0.0, 0.0],
            quaternion_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        assert!(bad.to_pose().is_none());
    }
}
