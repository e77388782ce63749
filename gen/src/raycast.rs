//! Ray casting against the scene meshes with parry3d (a BVH built once), independent of Mitsuba:
//! used to check rendered depth, and by the lidar simulation.

use nalgebra::{Isometry3, Point2, Vector3};
use parry3d::math::Vec3;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh as ParryMesh;
use relockit_core::PinholeCamera;
use relockit_core::ply::TriMesh;

use crate::{GenError, Result};

/// The scene geometry, ready for ray queries.
pub struct Raycaster {
    mesh: ParryMesh,
}

impl Raycaster {
    /// Merges `meshes` (world frame) into one BVH.
    pub fn new<'a>(meshes: impl IntoIterator<Item = &'a TriMesh>) -> Result<Raycaster> {
        let mut all = TriMesh::default();
        for m in meshes {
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
        Ok(Raycaster { mesh })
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
