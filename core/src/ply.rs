//! Binary little-endian PLY for triangle meshes (`x y z [nx ny nz] [u v]` float vertices,
//! `vertex_indices` faces), readable by Mitsuba, Open3D, MeshLab and Blender.

use std::io::Write;
use std::path::Path;

use crate::{Error, Result, atomic};

/// An indexed triangle mesh. `normals` and `uvs` are empty or one per vertex.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub uvs: Vec<[f32; 2]>,
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Appends `other`, re-indexing its triangles.
    pub fn append(&mut self, other: &TriMesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.uvs.extend_from_slice(&other.uvs);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }
}

/// Writes `mesh` as binary little-endian PLY, atomically.
pub fn write_ply_mesh(path: &Path, mesh: &TriMesh) -> Result<()> {
    let n = mesh.positions.len();
    let has_n = mesh.normals.len() == n && n > 0;
    let has_uv = mesh.uvs.len() == n && n > 0;
    if (!mesh.normals.is_empty() && !has_n) || (!mesh.uvs.is_empty() && !has_uv) {
        return Err(Error::format(
            path,
            "normals/uvs must be empty or one per vertex",
        ));
    }
    atomic::write_with(path, |w| {
        let mut header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment relockit {}\nelement vertex {n}\n\
             property float x\nproperty float y\nproperty float z\n",
            crate::TOOL_VERSION
        );
        if has_n {
            header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
        }
        if has_uv {
            header.push_str("property float u\nproperty float v\n");
        }
        header.push_str(&format!(
            "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
            mesh.triangles.len()
        ));
        w.write_all(header.as_bytes())?;
        for i in 0..n {
            for v in mesh.positions[i] {
                w.write_all(&v.to_le_bytes())?;
            }
            if has_n {
                for v in mesh.normals[i] {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
            if has_uv {
                for v in mesh.uvs[i] {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
        }
        for t in &mesh.triangles {
            w.write_all(&[3u8])?;
            for i in t {
                w.write_all(&(*i as i32).to_le_bytes())?;
            }
        }
        Ok(())
    })
}

/// Reads a binary little-endian PLY triangle mesh with float vertex properties (as written by
/// [`write_ply_mesh`]); unknown float vertex properties are skipped.
pub fn read_ply_mesh(path: &Path) -> Result<TriMesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |msg: &str| Error::format(path, format!("not a supported PLY mesh: {msg}"));
    let end = find_subslice(&bytes, b"end_header\n").ok_or_else(|| bad("no end_header"))?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("header is not text"))?;
    let mut lines = header.lines();
    if lines.next() != Some("ply") {
        return Err(bad("missing 'ply' magic"));
    }
    let (mut n_vert, mut n_face) = (None, None);
    let mut props: Vec<String> = Vec::new();
    let mut in_vertex = false;
    for line in lines {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", "binary_little_endian", _] => {}
            ["format", other, ..] => {
                return Err(bad(&format!(
                    "format {other} (binary_little_endian expected)"
                )));
            }
            ["element", "vertex", n] => {
                n_vert = Some(n.parse::<usize>().map_err(|_| bad("vertex count"))?);
                in_vertex = true;
            }
            ["element", "face", n] => {
                n_face = Some(n.parse::<usize>().map_err(|_| bad("face count"))?);
                in_vertex = false;
            }
            ["property", "float", name] if in_vertex => props.push((*name).to_string()),
            ["property", ty, _] if in_vertex => {
                return Err(bad(&format!("vertex property type {ty}")));
            }
            ["property", "list", "uchar", "int" | "uint", _] => {}
            _ => {}
        }
    }
    let n_vert = n_vert.ok_or_else(|| bad("no vertex element"))?;
    let n_face = n_face.unwrap_or(0);
    let idx = |name: &str| props.iter().position(|p| p == name);
    let (ix, iy, iz) = (
        idx("x").ok_or_else(|| bad("no x"))?,
        idx("y").ok_or_else(|| bad("no y"))?,
        idx("z").ok_or_else(|| bad("no z"))?,
    );
    let normal = (idx("nx"), idx("ny"), idx("nz"));
    let uv = (idx("u"), idx("v"));
    let stride = props.len() * 4;
    let mut data = &bytes[end + "end_header\n".len()..];
    if data.len() < n_vert * stride {
        return Err(bad(&format!(
            "truncated: {n_vert} vertices announced, file too short"
        )));
    }
    let f32_at = |rec: &[u8], i: usize| {
        f32::from_le_bytes([rec[4 * i], rec[4 * i + 1], rec[4 * i + 2], rec[4 * i + 3]])
    };
    let mut mesh = TriMesh::default();
    for k in 0..n_vert {
        let rec = &data[k * stride..(k + 1) * stride];
        mesh.positions
            .push([f32_at(rec, ix), f32_at(rec, iy), f32_at(rec, iz)]);
        if let (Some(a), Some(b), Some(c)) = normal {
            mesh.normals
                .push([f32_at(rec, a), f32_at(rec, b), f32_at(rec, c)]);
        }
        if let (Some(a), Some(b)) = uv {
            mesh.uvs.push([f32_at(rec, a), f32_at(rec, b)]);
        }
    }
    data = &data[n_vert * stride..];
    for k in 0..n_face {
        if data.len() < 13 || data[0] != 3 {
            return Err(bad(&format!("face {k}: truncated or not a triangle")));
        }
        let mut t = [0u32; 3];
        for (j, slot) in t.iter_mut().enumerate() {
            let o = 1 + 4 * j;
            let v = i32::from_le_bytes([data[o], data[o + 1], data[o + 2], data[o + 3]]);
            if v < 0 || v as usize >= n_vert {
                return Err(bad(&format!("face {k}: vertex index {v} out of range")));
            }
            *slot = v as u32;
        }
        mesh.triangles.push(t);
        data = &data[13..];
    }
    Ok(mesh)
}

fn find_subslice(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.ply");
        let mesh = TriMesh {
            positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]],
            normals: vec![[0.0, 0.0, 1.0]; 3],
            uvs: vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
            triangles: vec![[0, 1, 2]],
        };
        write_ply_mesh(&path, &mesh).expect("write");
        assert_eq!(read_ply_mesh(&path).expect("read"), mesh);
        let bytes = std::fs::read(&path).expect("read");
        std::fs::write(&path, &bytes[..bytes.len() - 5]).expect("truncate");
        let e = read_ply_mesh(&path).expect_err("truncated").to_string();
        assert!(e.contains("m.ply") && e.contains("truncated"), "{e}");
    }
}
