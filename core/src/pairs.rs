//! Relocalization-tracking pairs (`pairs/<split>.csv`): each row names a reference image and a query
//! image and, unless withheld, the ground-truth `refcam_from_querycam` as a 3x4 row-major matrix.
//!
//! Columns: `ref_sequence,ref_frame,ref_camera,query_sequence,query_frame,query_camera` and, with
//! ground truth, `distance_m,rotation_deg,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz`.

use std::fmt::Write as _;
use std::path::Path;

use crate::dataset::{Layout, Manifest};
use crate::pose::Pose;
use crate::{Error, Result, atomic};

const ID_HEADER: &str = "ref_sequence,ref_frame,ref_camera,query_sequence,query_frame,query_camera";
const GT_HEADER: &str = "distance_m,rotation_deg,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz";

/// One reference/query pair.
#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    pub ref_sequence: String,
    pub ref_frame: usize,
    pub ref_camera: String,
    pub query_sequence: String,
    pub query_frame: usize,
    pub query_camera: String,
    /// Ground truth, `None` in a withheld split.
    pub refcam_from_querycam: Option<Pose>,
}

impl Pair {
    /// The six id columns, comma-separated, in [`ID_HEADER`]'s order.
    pub fn id_columns(&self) -> String {
        format!(
            "{},{},{},{},{},{}",
            self.ref_sequence,
            self.ref_frame,
            self.ref_camera,
            self.query_sequence,
            self.query_frame,
            self.query_camera
        )
    }
}

/// Writes pairs as CSV atomically; `with_truth = false` writes the id columns only (a withheld split).
pub fn write_pairs(path: &Path, pairs: &[Pair], with_truth: bool) -> Result<()> {
    let mut s = String::from(ID_HEADER);
    if with_truth {
        s.push(',');
        s.push_str(GT_HEADER);
    }
    s.push('\n');
    for p in pairs {
        s.push_str(&p.id_columns());
        if with_truth {
            let t = p.refcam_from_querycam.ok_or_else(|| {
                Error::format(
                    path,
                    "a pair without ground truth in a file with ground truth",
                )
            })?;
            let _ = write!(
                s,
                ",{:.6},{:.6}",
                t.translation.vector.norm(),
                t.rotation.angle().to_degrees()
            );
            for v in crate::pose::to_3x4_row_major(&t) {
                let _ = write!(s, ",{v:.9}");
            }
        }
        s.push('\n');
    }
    atomic::write_bytes(path, s.as_bytes())
}

/// Reads a pairs file and checks every row against the dataset: sequences and cameras exist, frames
/// are inside the sequences and their images exist, rotations are orthonormal.
pub fn read_pairs(path: &Path, manifest: &Manifest, layout: &Layout) -> Result<Vec<Pair>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut lines = text.lines().enumerate();
    let header = lines.next().map(|(_, l)| l.trim()).unwrap_or("");
    let with_truth = if header == ID_HEADER {
        false
    } else if header == format!("{ID_HEADER},{GT_HEADER}") {
        true
    } else {
        return Err(Error::format(
            path,
            format!("unexpected header {header:?}; expected {ID_HEADER:?}[,{GT_HEADER}]"),
        ));
    };
    let ncols = if with_truth { 20 } else { 6 };
    let mut out = Vec::new();
    for (i, line) in lines {
        let lineno = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let bad = |msg: String| Error::format(path, format!("line {lineno}: {msg}"));
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != ncols {
            return Err(bad(format!("{} columns, expected {ncols}", f.len())));
        }
        let frame = |s: &str| {
            s.parse::<usize>()
                .map_err(|_| bad(format!("frame {s:?} is not a frame index")))
        };
        let (ref_frame, query_frame) = (frame(f[1])?, frame(f[4])?);
        for (seq, fr, cam, role) in [
            (f[0], ref_frame, f[2], "reference"),
            (f[3], query_frame, f[5], "query"),
        ] {
            let info = manifest
                .sequence(seq)
                .ok_or_else(|| bad(format!("{role} sequence {seq:?} is not in the benchmark")))?;
            if fr >= info.num_frames {
                return Err(bad(format!(
                    "{role} frame {fr} of {seq} does not exist ({} has {} frames)",
                    seq, info.num_frames
                )));
            }
            if manifest.rig().camera(cam).is_none() {
                return Err(bad(format!("{role} camera {cam:?} is not in the rig")));
            }
            let img = layout.rgb(seq, cam, fr);
            // A lidar-only benchmark (`generate-benchmark --lidar-only`) has no images to check.
            if manifest.renderer.name != crate::dataset::NO_RENDERER && !img.is_file() {
                return Err(bad(format!("{role} image {} is missing", img.display())));
            }
        }
        let refcam_from_querycam = if with_truth {
            let mut v = [0.0; 12];
            for (x, s) in v.iter_mut().zip(&f[8..20]) {
                *x = s.parse::<f64>().map_err(|e| bad(format!("pose: {e}")))?;
            }
            Some(crate::pose::from_3x4_row_major(&v).map_err(bad)?)
        } else {
            None
        };
        out.push(Pair {
            ref_sequence: f[0].to_string(),
            ref_frame,
            ref_camera: f[2].to_string(),
            query_sequence: f[3].to_string(),
            query_frame,
            query_camera: f[5].to_string(),
            refcam_from_querycam,
        });
    }
    Ok(out)
}
