//! The scene file's checks: every number within physical bounds, then the relations between keys
//! and the files they name.

use std::path::Path;

use super::*;

impl SceneConfig {
    /// Every number of the scene within physical bounds, the key named in the message: the
    /// relations between keys are checked by [`SceneConfig::validate`] after this.
    fn check_bounds(&self) -> std::result::Result<(), String> {
        use relockit_core::config_file::check_range;
        let t = &self.town;
        let m = &self.motion;
        let mut checks: Vec<(String, f64, f64, f64)> = vec![
            ("town.road_width_m".into(), t.road_width_m, 2.0, 200.0),
            (
                "town.sidewalk_width_m".into(),
                t.sidewalk_width_m,
                0.0,
                100.0,
            ),
            ("town.lights_per_100m".into(), t.lights_per_100m, 0.0, 200.0),
            ("town.trees_per_100m".into(), t.trees_per_100m, 0.0, 200.0),
            (
                "town.parked_cars_per_100m".into(),
                t.parked_cars_per_100m,
                0.0,
                200.0,
            ),
            (
                "town.clutter_per_100m".into(),
                t.clutter_per_100m,
                0.0,
                1000.0,
            ),
            (
                "town.facade_textures".into(),
                t.facade_textures as f64,
                0.0,
                256.0,
            ),
            (
                "motion.lateral_period_m".into(),
                m.lateral_period_m,
                0.0,
                1e5,
            ),
            ("motion.lane_offset_m".into(), m.lane_offset_m, -50.0, 50.0),
            ("motion.wander_m".into(), m.wander_m, 0.0, 50.0),
            (
                "motion.roll_pitch_jitter_deg".into(),
                m.roll_pitch_jitter_deg,
                0.0,
                45.0,
            ),
            ("motion.turn_radius_m".into(), m.turn_radius_m, 0.0, 1000.0),
            (
                "recording.image_every".into(),
                self.recording.image_every as f64,
                0.0,
                1e6,
            ),
            (
                "pairs.cross_camera_max_angle_deg".into(),
                self.pairs.cross_camera_max_angle_deg,
                0.0,
                180.0,
            ),
            (
                "pairs.max_distance_m".into(),
                self.pairs.max_distance_m,
                0.0,
                1e4,
            ),
            (
                "pairs.query_every".into(),
                self.pairs.query_every as f64,
                1.0,
                1e6,
            ),
        ];
        for (i, name) in ["building_height_m", "building_width_m", "building_depth_m"]
            .iter()
            .enumerate()
        {
            let v = [t.building_height_m, t.building_width_m, t.building_depth_m][i];
            for (k, x) in v.iter().enumerate() {
                checks.push((format!("town.{name}[{k}]"), *x, 0.0, 1000.0));
            }
        }
        for k in 0..2 {
            checks.push((format!("motion.speed_mps[{k}]"), m.speed_mps[k], 0.0, 100.0));
            checks.push((
                format!("motion.lateral_offset_m[{k}]"),
                m.lateral_offset_m[k],
                -50.0,
                50.0,
            ));
        }
        for (i, c) in self.rig.cameras.iter().enumerate() {
            for (k, x) in c.position_m.iter().enumerate() {
                checks.push((
                    format!("rig.cameras[{i}].position_m[{k}]"),
                    *x,
                    -100.0,
                    100.0,
                ));
            }
            for (key, x) in [
                ("yaw_deg", c.yaw_deg),
                ("pitch_deg", c.pitch_deg),
                ("roll_deg", c.roll_deg),
            ] {
                checks.push((format!("rig.cameras[{i}].{key}"), x, -360.0, 360.0));
            }
        }
        for (i, r) in self.routes.iter().enumerate() {
            checks.push((format!("routes[{i}].start_m"), r.start_m, 0.0, 1e6));
            checks.push((format!("routes[{i}].length_m"), r.length_m, 0.0, 1e6));
        }
        for (i, l) in self.lidars.iter().enumerate() {
            let p = format!("lidars[{i}]");
            for (k, x) in l.position_m.iter().enumerate() {
                checks.push((format!("{p}.position_m[{k}]"), *x, -100.0, 100.0));
            }
            for (key, x, lo, hi) in [
                ("yaw_deg", l.yaw_deg, -360.0, 360.0),
                ("pitch_deg", l.pitch_deg, -360.0, 360.0),
                ("roll_deg", l.roll_deg, -360.0, 360.0),
                ("rate_hz", l.rate_hz, 0.0, 1000.0),
                ("max_range_m", l.max_range_m, 0.0, 10_000.0),
                ("range_noise_m", l.range_noise_m, 0.0, 100.0),
                ("beams", l.beams as f64, 0.0, 100_000.0),
                ("fov_deg", l.fov_deg, 0.0, 360.0),
                ("rings", l.rings as f64, 0.0, 1024.0),
                ("azimuth_steps", l.azimuth_steps as f64, 0.0, 100_000.0),
                ("vertical_fov_deg[0]", l.vertical_fov_deg[0], -90.0, 90.0),
                ("vertical_fov_deg[1]", l.vertical_fov_deg[1], -90.0, 90.0),
            ] {
                checks.push((format!("{p}.{key}"), x, lo, hi));
            }
        }
        let o = &self.odometry;
        for (key, x) in [
            ("translation_noise", o.translation_noise),
            ("rotation_noise_deg_per_m", o.rotation_noise_deg_per_m),
            ("scale_bias", o.scale_bias),
            ("scale_walk_per_sqrt_m", o.scale_walk_per_sqrt_m),
        ] {
            checks.push((format!("odometry.{key}"), x, 0.0, 10.0));
        }
        for (i, mk) in self.markers.iter().enumerate() {
            checks.push((format!("markers[{i}].radius_m"), mk.radius_m, 0.0, 100.0));
            for k in 0..3 {
                checks.push((
                    format!("markers[{i}].position_m[{k}]"),
                    mk.position_m[k],
                    -1e5,
                    1e5,
                ));
                checks.push((
                    format!("markers[{i}].radiance[{k}]"),
                    mk.radiance[k],
                    0.0,
                    1e6,
                ));
            }
        }
        for (key, v, lo, hi) in checks {
            check_range(&key, v, lo, hi)?;
        }
        Ok(())
    }

    /// Checks ranges and consistency; `path` is named in every message.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |msg: String| {
            Err(GenError::Scene {
                path: path.to_path_buf(),
                msg,
            })
        };
        let t = &self.town;
        let r = &self.render;
        let m = &self.motion;
        let range_ok = |v: [f64; 2]| v[0].is_finite() && v[1].is_finite() && v[0] <= v[1];
        relockit_core::names::check("scene", &self.name).map_err(|m| GenError::Scene {
            path: path.to_path_buf(),
            msg: m,
        })?;
        if let Err(msg) = self.check_bounds() {
            return bad(msg);
        }
        // Values that size memory or time have an upper limit too (the limit is in the message).
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= MAX_FPS) {
            return bad(format!("fps = {} must be in (0, {MAX_FPS}]", self.fps));
        }
        if t.blocks[0] == 0
            || t.blocks[1] == 0
            || t.blocks[0] > MAX_BLOCKS
            || t.blocks[1] > MAX_BLOCKS
        {
            return bad(format!(
                "town.blocks = {:?} must be within [1, 1] ..= [{MAX_BLOCKS}, {MAX_BLOCKS}]",
                t.blocks
            ));
        }
        if m.max_frames > MAX_FRAMES {
            return bad(format!(
                "motion.max_frames = {} must be at most {MAX_FRAMES} per sequence",
                m.max_frames
            ));
        }
        if !(t.road_width_m > 2.0 && t.sidewalk_width_m >= 0.0) {
            return bad("town.road_width_m must exceed 2 and town.sidewalk_width_m be >= 0".into());
        }
        for (name, v) in [
            ("town.building_height_m", t.building_height_m),
            ("town.building_width_m", t.building_width_m),
            ("town.building_depth_m", t.building_depth_m),
            ("motion.speed_mps", m.speed_mps),
            ("motion.lateral_offset_m", m.lateral_offset_m),
        ] {
            if !range_ok(v) {
                return bad(format!("{name} = {v:?} must be [min, max] with min <= max"));
            }
        }
        if !(m.lateral_period_m == 0.0 || m.lateral_period_m >= 1.0)
            || !m.lateral_period_m.is_finite()
        {
            return bad(format!(
                "motion.lateral_period_m = {} must be 0 (a constant offset per drive) or at least 1 m",
                m.lateral_period_m
            ));
        }
        if t.building_height_m[0] <= 0.0
            || t.building_width_m[0] < 2.0
            || t.building_depth_m[0] < 2.0
        {
            return bad(
                "town.building_height_m[0] must be positive, town.building_width_m[0] and town.building_depth_m[0] at least 2 m"
                    .into(),
            );
        }
        for (i, size) in t.block_size_m.iter().enumerate() {
            if !size.is_finite() || *size > MAX_BLOCK_SIZE_M {
                return bad(format!(
                    "town.block_size_m[{i}] = {size} must be at most {MAX_BLOCK_SIZE_M} m"
                ));
            }
            let inner = size - t.road_width_m - 2.0 * t.sidewalk_width_m;
            if inner.is_nan() || inner < 2.0 * t.building_depth_m[1] {
                return bad(format!(
                    "town.block_size_m[{i}] = {size} leaves {inner:.1} m inside the sidewalks, less than two building depths ({} m)",
                    2.0 * t.building_depth_m[1]
                ));
            }
        }
        if t.facade_textures == 0 && t.extra_facade_textures.is_empty() {
            return bad(
                "town.facade_textures must be at least 1 (or give extra_facade_textures)".into(),
            );
        }
        if !(t.texture_px_per_m > 0.0 && t.texture_px_per_m <= 256.0) {
            return bad(format!(
                "town.texture_px_per_m = {} must be in (0, 256]",
                t.texture_px_per_m
            ));
        }
        if r.width < 8 || r.height < 8 || r.width > 8192 || r.height > 8192 {
            return bad(format!(
                "render.width x render.height = {}x{} must be within 8..=8192",
                r.width, r.height
            ));
        }
        if !(r.hfov_deg > 1.0 && r.hfov_deg < 170.0) {
            return bad(format!(
                "render.hfov_deg = {} must be in (1, 170)",
                r.hfov_deg
            ));
        }
        if r.spp == 0 || r.spp > MAX_SPP {
            return bad(format!(
                "render.spp = {} must be within 1..={MAX_SPP}",
                r.spp
            ));
        }
        if r.max_bounces > MAX_BOUNCES {
            return bad(format!(
                "render.max_bounces = {} must be at most {MAX_BOUNCES}",
                r.max_bounces
            ));
        }
        if r.rr_depth == 0 || r.rr_depth > MAX_BOUNCES + 1 {
            return bad(format!(
                "render.rr_depth = {} must be within 1..={} (1: roulette from the camera ray's hit)",
                r.rr_depth,
                MAX_BOUNCES + 1
            ));
        }
        if !(r.depth_scale > 0.0 && r.max_depth_m > 0.0 && r.max_depth_m * r.depth_scale <= 65535.0)
        {
            return bad(format!(
                "render.max_depth_m = {} with depth_scale = {} does not fit 16-bit depth (max_depth_m * depth_scale <= 65535)",
                r.max_depth_m, r.depth_scale
            ));
        }
        if self.rig.cameras.is_empty() {
            return bad("rig.cameras is empty: give at least one camera".into());
        }
        let mut names = std::collections::BTreeSet::new();
        for c in &self.rig.cameras {
            if !names.insert(c.name.as_str()) {
                return bad(format!("rig camera name {:?} is used twice", c.name));
            }
            relockit_core::names::check("rig camera", &c.name).map_err(|m| GenError::Scene {
                path: path.to_path_buf(),
                msg: m,
            })?;
            let nums = [
                c.yaw_deg,
                c.pitch_deg,
                c.roll_deg,
                c.position_m[0],
                c.position_m[1],
                c.position_m[2],
            ];
            if nums.iter().any(|v| !v.is_finite()) {
                return bad(format!("rig camera {:?} has a non-finite number", c.name));
            }
        }
        if m.speed_mps[0] <= 0.0 || m.turn_radius_m <= t.road_width_m / 2.0 {
            return bad("motion.speed_mps must be positive and motion.turn_radius_m exceed half the road width".into());
        }
        if self.weathers.is_empty() {
            return bad("weathers is empty: name at least one".into());
        }
        let mut weather_names = std::collections::BTreeSet::new();
        for w in &self.weathers {
            relockit_core::names::check("weather", w).map_err(|m| GenError::Scene {
                path: path.to_path_buf(),
                msg: m,
            })?;
            if !weather_names.insert(w.as_str()) {
                return bad(format!("weather {w:?} is listed twice in weathers"));
            }
            if w.contains(SEQUENCE_SEPARATOR) {
                return bad(format!(
                    "weather name {w:?} holds {SEQUENCE_SEPARATOR:?}, the separator of sequence names (ROUTE{SEQUENCE_SEPARATOR}WEATHER): two drives could get one name"
                ));
            }
        }
        if self.routes.is_empty() {
            return bad("routes is empty: give at least one [[routes]]".into());
        }
        let mut route_names = std::collections::BTreeSet::new();
        for route in &self.routes {
            relockit_core::names::check("route", &route.name).map_err(|m| GenError::Scene {
                path: path.to_path_buf(),
                msg: m,
            })?;
            if !route_names.insert(route.name.as_str()) {
                return bad(format!("route name {:?} is used twice", route.name));
            }
            if route.name.contains(SEQUENCE_SEPARATOR) {
                return bad(format!(
                    "route name {:?} holds {SEQUENCE_SEPARATOR:?}, the separator of sequence names (ROUTE{SEQUENCE_SEPARATOR}WEATHER): two drives could get one name",
                    route.name
                ));
            }
            if !["train", "val", "test"].contains(&route.split.as_str()) {
                return bad(format!(
                    "route {:?}: split {:?} must be train, val or test",
                    route.name, route.split
                ));
            }
            if route.waypoints.len() < 2 {
                return bad(format!(
                    "route {:?}: needs at least two waypoints",
                    route.name
                ));
            }
            for w in route.waypoints.windows(2) {
                let (a, b) = (w[0], w[1]);
                if a == b || (a[0] != b[0] && a[1] != b[1]) {
                    return bad(format!(
                        "route {:?}: waypoints {a:?} and {b:?} are not on one street (share i or j, and differ)",
                        route.name
                    ));
                }
            }
            for w in &route.waypoints {
                if w[0] > t.blocks[0] || w[1] > t.blocks[1] {
                    return bad(format!(
                        "route {:?}: waypoints entry {w:?} is outside the town (intersections 0..={} x 0..={})",
                        route.name, t.blocks[0], t.blocks[1]
                    ));
                }
            }
            if !(route.start_m >= 0.0 && route.length_m >= 0.0) {
                return bad(format!(
                    "route {:?}: start_m and length_m must be >= 0",
                    route.name
                ));
            }
        }
        let mut lidar_names = std::collections::BTreeSet::new();
        for l in &self.lidars {
            l.validate().map_err(|msg| GenError::Scene {
                path: path.to_path_buf(),
                msg,
            })?;
            relockit_core::names::check("lidar", &l.name).map_err(|m| GenError::Scene {
                path: path.to_path_buf(),
                msg: m,
            })?;
            if !lidar_names.insert(l.name.as_str()) {
                return bad(format!("lidar name {:?} is used twice", l.name));
            }
        }
        self.odometry.validate().map_err(|msg| GenError::Scene {
            path: path.to_path_buf(),
            msg,
        })?;
        if !self.pairs.reference_weather.is_empty()
            && !self.weathers.contains(&self.pairs.reference_weather)
        {
            return bad(format!(
                "pairs.reference_weather {:?} is not one of the weathers {:?}",
                self.pairs.reference_weather, self.weathers
            ));
        }
        if self.pairs.max_distance_m.is_nan() || self.pairs.max_distance_m <= 0.0 {
            return bad(format!(
                "pairs.max_distance_m = {} must be positive",
                self.pairs.max_distance_m
            ));
        }
        if self.pairs.query_every == 0 {
            return bad("pairs.query_every must be at least 1".into());
        }
        for mk in &self.markers {
            if mk.radius_m.is_nan()
                || mk.radius_m <= 0.0
                || mk.position_m.iter().any(|v| !v.is_finite())
            {
                return bad("markers need a positive radius_m and a finite position_m".into());
            }
        }
        Ok(())
    }
}
