//! Lidar scans and point clouds as binary little-endian PLY: `x y z` (float32, metres, sensor or
//! world frame as the file's place says), `intensity` (float32, 0..1), `ring` (uint16), readable by
//! Open3D, CloudCompare and numpy (`plyfile`).

use std::io::Write;
use std::path::Path;

use crate::{Error, Result, atomic};

/// A point cloud with per-point intensity and ring (beam) index.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
    pub ring: Vec<u16>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    pub fn push(&mut self, p: [f32; 3], intensity: f32, ring: u16) {
        self.points.push(p);
        self.intensity.push(intensity);
        self.ring.push(ring);
    }
}

const RECORD: usize = 4 * 4 + 2;

/// Writes a cloud as binary little-endian PLY, atomically.
pub fn write_ply_cloud(path: &Path, cloud: &PointCloud) -> Result<()> {
    let n = cloud.len();
    if cloud.intensity.len() != n || cloud.ring.len() != n {
        return Err(Error::format(
            path,
            "intensity and ring must have one value per point",
        ));
    }
    atomic::write_with(path, |w| {
        let header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment relockit {}\nelement vertex {n}\n\
             property float x\nproperty float y\nproperty float z\nproperty float intensity\n\
             property ushort ring\nend_header\n",
            crate::TOOL_VERSION
        );
        w.write_all(header.as_bytes())?;
        let mut buf = Vec::with_capacity(n * RECORD);
        for i in 0..n {
            for v in cloud.points[i] {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            buf.extend_from_slice(&cloud.intensity[i].to_le_bytes());
            buf.extend_from_slice(&cloud.ring[i].to_le_bytes());
        }
        w.write_all(&buf)
    })
}

/// Reads a cloud written by [`write_ply_cloud`] (the exact property layout is checked).
pub fn read_ply_cloud(path: &Path) -> Result<PointCloud> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |msg: &str| Error::format(path, format!("not a relockit lidar PLY: {msg}"));
    let marker = b"end_header\n";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .ok_or_else(|| bad("no end_header"))?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("header is not text"))?;
    let mut n = None;
    let mut props = Vec::new();
    for line in header.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", fmt, _] if *fmt != "binary_little_endian" => {
                return Err(bad(&format!("format {fmt}")));
            }
            ["element", "vertex", k] => {
                n = Some(k.parse::<usize>().map_err(|_| bad("vertex count"))?)
            }
            ["element", other, _] if *other != "vertex" => {
                return Err(bad(&format!("unexpected element {other}")));
            }
            ["property", ty, name] => props.push(format!("{ty} {name}")),
            _ => {}
        }
    }
    let expected = [
        "float x",
        "float y",
        "float z",
        "float intensity",
        "ushort ring",
    ];
    if props != expected {
        return Err(bad(&format!("properties {props:?}, expected {expected:?}")));
    }
    let n = n.ok_or_else(|| bad("no vertex element"))?;
    let data = &bytes[end + marker.len()..];
    if data.len() != n * RECORD {
        return Err(bad(&format!(
            "{n} points announced but {} data bytes (truncated?)",
            data.len()
        )));
    }
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let mut cloud = PointCloud::default();
    for rec in data.chunks_exact(RECORD) {
        let p = [f(&rec[0..4]), f(&rec[4..8]), f(&rec[8..12])];
        if p.iter().any(|v| !v.is_finite()) {
            return Err(bad("a point is not finite"));
        }
        cloud.push(p, f(&rec[12..16]), u16::from_le_bytes([rec[16], rec[17]]));
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("scan.ply");
        let mut c = PointCloud::default();
        c.push([1.0, 2.0, 3.0], 0.5, 7);
        c.push([-1.0, 0.0, 30.0], 0.1, 31);
        write_ply_cloud(&p, &c).expect("write");
        assert_eq!(read_ply_cloud(&p).expect("read"), c);
        let bytes = std::fs::read(&p).expect("read");
        std::fs::write(&p, &bytes[..bytes.len() - 3]).expect("truncate");
        let e = read_ply_cloud(&p).expect_err("truncated").to_string();
        assert!(e.contains("scan.ply") && e.contains("truncated"), "{e}");
    }
}
