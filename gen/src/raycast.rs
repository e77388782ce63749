//! Ray casting against the scene meshes with parry3d (a BVH built once), independent of Mitsuba:
//! used to check rendered depth, and by the lidar simulation.

use nalgebra::{Isometry3, Point2, Vector3};
use parry3d::math::Vec3;
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::{CompositeShapeRef, TriMesh as ParryMesh};
use relockit_core::PinholeCamera;
use relockit_core::ply::TriMesh;

use crate::{GenError, Result};

/// The scene geometry, ready for ray queries.
pub struct Raycaster {
    mesh: ParryMesh,
    /// Lidar reflectivity (0..1) of every triangle.
    reflectivity: Vec<f32>,
}

impl Raycaster {
    /// Merges `meshes` (world frame) into one BVH, every triangle with reflectivity 1.
    pub fn new<'a>(meshes: impl IntoIterator<Item = &'a TriMesh>) -> Result<Raycaster> {
        Self::with_reflectivity(meshes.into_iter().map(|m| (m, 1.0)))
    }

    /// Merges `(mesh, reflectivity)` pairs into one BVH.
    pub fn with_reflectivity<'a>(
        meshes: impl IntoIterator<Item = (&'a TriMesh, f32)>,
    ) -> Result<Raycaster> {
        let mut all = TriMesh::default();
        let mut reflectivity = Vec::new();
        for (m, r) in meshes {
            reflectivity.extend(std::iter::repeat_n(r, m.triangles.len()));
            all.append(&TriMesh {
                positions: m.positions.clone(),
                normals: Vec::new(),
                uvs: Vec::new(),
                triangles: m.triangles.clone(),
            });
        }
        let vertices = all
            .positions
            .iter()
            .map(|p| Vec3::new(p[0], p[1], p[2]))
            .collect();
        let mesh = ParryMesh::new(vertices, all.triangles)
            .map_err(|e| GenError::Other(format!("cannot build the ray-casting mesh: {e:?}")))?;
        Ok(Raycaster { mesh, reflectivity })
    }

    /// Like [`Raycaster::cast`], also returning the unit surface normal and the reflectivity.
    pub fn cast_with_normal(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        max_dist: f64,
    ) -> Option<(f64, Vector3<f64>, f64)> {
        let d = dir.normalize();
        let ray = Ray::new(
            Vec3::new(origin.x as f32, origin.y as f32, origin.z as f32),
            Vec3::new(d.x as f32, d.y as f32, d.z as f32),
        );
        let (tri, hit) = CompositeShapeRef(&self.mesh).cast_local_ray_and_get_normal(
            &ray,
            max_dist as f32,
            true,
        )?;
        let n = Vector3::new(
            f64::from(hit.normal.x),
            f64::from(hit.normal.y),
            f64::from(hit.normal.z),
        );
        let r = self.reflectivity.get(tri as usize).copied().unwrap_or(1.0);
        Some((f64::from(hit.time_of_impact), n, f64::from(r)))
    }

    /// Distance from `p` to the nearest surface point.
    pub fn distance_to_surface(&self, p: &Vector3<f64>) -> f64 {
        let q = Vec3::new(p.x as f32, p.y as f32, p.z as f32);
        let proj = self.mesh.project_local_point(q, false);
        f64::from((proj.point - q).length())
    }

    /// Distance along the unit direction `dir` from `origin` to the first hit within `max_dist`.
    pub fn cast(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, max_dist: f64) -> Option<f64> {
        let d = dir.normalize();
        let ray = Ray::new(
            Vec3::new(origin.x as f32, origin.y as f32, origin.z as f32),
            Vec3::new(d.x as f32, d.y as f32, d.z as f32),
        );
        self.mesh
            .cast_local_ray(&ray, max_dist as f32, true)
            .map(f64::from)
    }

    /// z-depth (0 = no hit within `max_depth`) through every pixel centre of `cam` at `world_from_cam`.
    pub fn depth_image(
        &self,
        cam: &PinholeCamera,
        world_from_cam: &Isometry3<f64>,
        max_depth: f64,
    ) -> Vec<f32> {
        let origin = world_from_cam.translation.vector;
        let mut out = Vec::with_capacity((cam.width * cam.height) as usize);
        for v in 0..cam.height {
            for u in 0..cam.width {
                let ray_cam = cam.ray(&Point2::new(f64::from(u), f64::from(v)));
                let dir = world_from_cam.rotation * ray_cam;
                // Cast far enough that every z <= max_depth is reached along this ray.
                let z = self
                    .cast(&origin, &dir, max_depth * ray_cam.norm())
                    .map(|t| t / ray_cam.norm())
                    .filter(|z| *z < max_depth);
                out.push(z.unwrap_or(0.0) as f32);
            }
        }
        out
    }
}
