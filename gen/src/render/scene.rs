//! The Mitsuba scene of one weather, as a dict for `mi.load_dict`, and the one place where
//! relockit's camera frame is converted to Mitsuba's.

use std::path::Path;

use nalgebra::Matrix4;
use relockit_core::pose::Pose;
use serde_json::{Value, json};

use crate::config::RenderConfig;
use crate::textures::weather_changes;
use crate::town::{Finish, Material, Town};
use crate::weather::Weather;

/// Mitsuba's sensor `to_world` for a camera at `world_from_cam` (relockit camera frame).
///
/// Mitsuba's perspective camera looks along its local +z like relockit's, but its local +x points
/// to the image *left* and +y *up*, while relockit's point right and down: the two frames differ by
/// a half turn about the optical axis, `diag(-1, -1, 1)`. World frames are the same (z up).
pub fn mitsuba_to_world(world_from_cam: &Pose) -> [f64; 16] {
    let flip = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0));
    let m = world_from_cam.to_homogeneous() * flip;
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// The file name of texture `name` as seen in `weather` (weather variants for ground surfaces).
pub fn texture_file(name: &str, weather_name: &str, changed: bool) -> String {
    if changed {
        format!("{name}__{weather_name}.png")
    } else {
        format!("{name}.png")
    }
}

fn rgb(v: [f64; 3]) -> Value {
    json!({"type": "rgb", "value": v})
}

fn bsdf(m: &Material, weather_name: &str, weather: &Weather, textures_dir: &Path) -> Value {
    let changed = weather_changes(m.kind, weather);
    let reflectance = match &m.texture {
        Some(t) => json!({
            "type": "bitmap",
            "filename": textures_dir.join(texture_file(t, weather_name, changed)).display().to_string(),
            "filter_type": "bilinear",
            "wrap_mode": "repeat",
        }),
        None => rgb(m.rgb),
    };
    match m.finish {
        Finish::Emitter(_) => json!({"type": "diffuse", "reflectance": rgb([0.0; 3])}),
        Finish::Glossy(alpha) => json!({
            "type": "roughplastic", "distribution": "ggx", "alpha": alpha, "diffuse_reflectance": reflectance,
        }),
        Finish::Matte if changed && weather.wetness > 0.0 => json!({
            "type": "roughplastic",
            "distribution": "ggx",
            "alpha": 0.4 * (1.0 - weather.wetness) + 0.02 * weather.wetness,
            "int_ior": 1.33,
            "diffuse_reflectance": reflectance,
        }),
        Finish::Matte => json!({"type": "diffuse", "reflectance": reflectance}),
    }
}

/// Mitsuba's path tracer with at most `max_depth` path vertices, Russian roulette from `rr_depth`.
pub fn path_integrator(max_depth: u32, rr_depth: u32) -> Value {
    json!({"type": "path", "max_depth": max_depth, "rr_depth": rr_depth})
}

/// The scene dict: the town's meshes (PLY files in `meshes_dir`), the weather's lights, one sensor.
pub fn scene_dict(
    town: &Town,
    meshes_dir: &Path,
    textures_dir: &Path,
    weather_name: &str,
    weather: &Weather,
    render: &RenderConfig,
) -> Value {
    let mut scene = serde_json::Map::new();
    scene.insert("type".into(), json!("scene"));
    scene.insert(
        "integrator".into(),
        path_integrator(render.max_bounces + 1, render.rr_depth),
    );
    let identity: Vec<f64> = mitsuba_to_world(&Pose::identity()).to_vec();
    scene.insert(
        "sensor".into(),
        json!({
            "type": "perspective",
            "fov": render.hfov_deg,
            "fov_axis": "x",
            "near_clip": 0.05,
            "far_clip": 2000.0,
            "to_world": identity,
            "film": {
                "type": "hdrfilm",
                "width": render.width,
                "height": render.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
                "component_format": "float32",
            },
            "sampler": {"type": "independent", "sample_count": render.spp},
        }),
    );
    if weather.has_sun() {
        scene.insert(
            "sun".into(),
            json!({"type": "directional", "direction": weather.sun_direction(), "irradiance": rgb(weather.sun_irradiance)}),
        );
    }
    scene.insert(
        "sky".into(),
        json!({"type": "constant", "radiance": rgb(weather.sky_radiance)}),
    );
    if weather.has_street_lights() {
        for (k, p) in town.lamps.iter().enumerate() {
            scene.insert(
                format!("lamp_{k}"),
                json!({"type": "point", "position": p, "intensity": rgb(weather.street_lights)}),
            );
        }
    }
    for (name, group) in &town.groups {
        let mut shape = json!({
            "type": "ply",
            "filename": meshes_dir.join(format!("{name}.ply")).display().to_string(),
            "bsdf": bsdf(&group.material, weather_name, weather, textures_dir),
        });
        if let Finish::Emitter(radiance) = group.material.finish {
            shape["emitter"] = json!({"type": "area", "radiance": rgb(radiance)});
        }
        scene.insert(format!("mesh_{name}"), shape);
    }
    Value::Object(scene)
}
