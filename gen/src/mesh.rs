//! Mesh primitives with normals and texture coordinates: quads, oriented boxes, icospheres.
//!
//! Texture coordinates are in metres divided by the texture's tile size, so textures keep their
//! physical scale on surfaces of any size (Mitsuba repeats them).

use nalgebra::{Rotation3, Vector3};
use relockit_core::ply::TriMesh;

fn f3(v: Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// Appends a planar quad `a b c d` (counter-clockwise seen from the front) with per-corner uvs.
pub fn push_quad(mesh: &mut TriMesh, corners: [Vector3<f64>; 4], uvs: [[f64; 2]; 4]) {
    let n = (corners[1] - corners[0]).cross(&(corners[3] - corners[0]));
    let n = if n.norm() > 0.0 {
        n.normalize()
    } else {
        Vector3::z()
    };
    let base = mesh.positions.len() as u32;
    for (c, uv) in corners.iter().zip(uvs) {
        mesh.positions.push(f3(*c));
        mesh.normals.push(f3(n));
        mesh.uvs.push([uv[0] as f32, uv[1] as f32]);
    }
    mesh.triangles.push([base, base + 1, base + 2]);
    mesh.triangles.push([base, base + 2, base + 3]);
}

/// A horizontal rectangle at height `z`, facing up; uv = world xy / `tile_m`.
pub fn push_ground_rect(
    mesh: &mut TriMesh,
    min: [f64; 2],
    max: [f64; 2],
    z: f64,
    tile_m: [f64; 2],
) {
    let c = [
        Vector3::new(min[0], min[1], z),
        Vector3::new(max[0], min[1], z),
        Vector3::new(max[0], max[1], z),
        Vector3::new(min[0], max[1], z),
    ];
    let uv = c.map(|p| [p.x / tile_m[0], p.y / tile_m[1]]);
    push_quad(mesh, c, uv);
}

/// Which faces of a box to texture how.
#[derive(Clone, Copy, Debug)]
pub struct BoxUv {
    /// Tile size (horizontal, vertical) in metres for the four side faces.
    pub side_tile_m: [f64; 2],
    /// Tile size in metres for the top face.
    pub top_tile_m: [f64; 2],
    /// Offset added to the side u coordinate (varies facades between buildings).
    pub u_offset: f64,
}

impl BoxUv {
    pub fn uniform(tile_m: f64) -> Self {
        BoxUv {
            side_tile_m: [tile_m, tile_m],
            top_tile_m: [tile_m, tile_m],
            u_offset: 0.0,
        }
    }
}

/// An oriented box standing on `z0`: centre `(cx, cy)`, size `(sx, sy, sz)`, rotated by `yaw`
/// about z. Side faces are written to `sides`, the top to `top` (the bottom is omitted).
/// Side v is 1 at the bottom edge and decreases upwards by height / tile, so every wall starts
/// with the bottom row of its texture at street level (image rows go down).
pub fn push_box(
    sides: &mut TriMesh,
    top: &mut TriMesh,
    center: [f64; 2],
    z0: f64,
    size: [f64; 3],
    yaw: f64,
    uv: BoxUv,
) {
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    let (hx, hy) = (size[0] / 2.0, size[1] / 2.0);
    let z1 = z0 + size[2];
    let p = |x: f64, y: f64, z: f64| {
        r * Vector3::new(x, y, 0.0) + Vector3::new(center[0], center[1], z)
    };
    // Footprint corners counter-clockwise seen from above.
    let foot = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)];
    let mut u0 = uv.u_offset;
    for i in 0..4 {
        let (ax, ay) = foot[i];
        let (bx, by) = foot[(i + 1) % 4];
        let len = ((bx - ax).powi(2) + (by - ay).powi(2)).sqrt();
        let (tu, tv) = (uv.side_tile_m[0], uv.side_tile_m[1]);
        let u1 = u0 + len / tu;
        // Outward-facing: bottom-left, bottom-right, top-right, top-left seen from outside.
        push_quad(
            sides,
            [p(ax, ay, z0), p(bx, by, z0), p(bx, by, z1), p(ax, ay, z1)],
            [
                [u0, 1.0],
                [u1, 1.0],
                [u1, 1.0 - size[2] / tv],
                [u0, 1.0 - size[2] / tv],
            ],
        );
        u0 = u1;
    }
    let corners = foot.map(|(x, y)| p(x, y, z1));
    let uvs = corners.map(|c| [c.x / uv.top_tile_m[0], c.y / uv.top_tile_m[1]]);
    push_quad(top, corners, uvs);
}

/// An icosphere (subdivided icosahedron) with spherical uvs.
pub fn push_icosphere(mesh: &mut TriMesh, center: [f64; 3], radius: [f64; 3], subdivisions: u32) {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut verts: Vec<Vector3<f64>> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Vector3::new(x, y, z).normalize())
    .collect();
    let mut faces: Vec<[usize; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut cache = std::collections::HashMap::new();
        let mut mid = |a: usize, b: usize, verts: &mut Vec<Vector3<f64>>| {
            let key = (a.min(b), a.max(b));
            *cache.entry(key).or_insert_with(|| {
                verts.push(((verts[a] + verts[b]) / 2.0).normalize());
                verts.len() - 1
            })
        };
        let mut next = Vec::with_capacity(faces.len() * 4);
        for [a, b, c] in faces {
            let ab = mid(a, b, &mut verts);
            let bc = mid(b, c, &mut verts);
            let ca = mid(c, a, &mut verts);
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        faces = next;
    }
    let base = mesh.positions.len() as u32;
    for v in &verts {
        let p = Vector3::new(
            center[0] + radius[0] * v.x,
            center[1] + radius[1] * v.y,
            center[2] + radius[2] * v.z,
        );
        let n = Vector3::new(v.x / radius[0], v.y / radius[1], v.z / radius[2]).normalize();
        mesh.positions.push(f3(p));
        mesh.normals.push(f3(n));
        let u = 0.5 + v.y.atan2(v.x) / std::f64::consts::TAU;
        let w = 0.5 - v.z.asin() / std::f64::consts::PI;
        mesh.uvs.push([(u * 4.0) as f32, (w * 2.0) as f32]);
    }
    for [a, b, c] in faces {
        mesh.triangles
            .push([base + a as u32, base + b as u32, base + c as u32]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_normals_point_outwards() {
        let (mut sides, mut top) = (TriMesh::default(), TriMesh::default());
        push_box(
            &mut sides,
            &mut top,
            [10.0, 5.0],
            0.0,
            [4.0, 2.0, 3.0],
            0.3,
            BoxUv::uniform(1.0),
        );
        assert_eq!(sides.triangles.len(), 8);
        for (p, n) in sides.positions.iter().zip(&sides.normals) {
            let out = Vector3::new(p[0] as f64 - 10.0, p[1] as f64 - 5.0, 0.0);
            let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            assert!(out.dot(&n) > 0.0);
        }
        assert!(top.normals.iter().all(|n| n[2] > 0.99));
    }

    #[test]
    fn icosphere_is_on_the_sphere() {
        let mut m = TriMesh::default();
        push_icosphere(&mut m, [1.0, 2.0, 3.0], [0.5, 0.5, 0.5], 2);
        assert_eq!(m.triangles.len(), 320);
        for p in &m.positions {
            let d = ((p[0] - 1.0).powi(2) + (p[1] - 2.0).powi(2) + (p[2] - 3.0).powi(2)).sqrt();
            assert!((d - 0.5).abs() < 1e-5);
        }
    }
}
