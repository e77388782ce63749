//! Random towns for measuring the lidar alignment over many layouts (`relockit bench towns`): a
//! scene drawn from one seed with the generator's own knobs — the grid's size and block sizes,
//! street widths, building sizes, lamp, tree, car and clutter spacing, drive speeds and lateral
//! offsets — and four routes of the kinds that stress a lidar alignment: a one-sided edge street
//! (buildings on one side only, repeating lamps and trees), a long straight corridor across the
//! whole town, a drive with turns, and a short drive. The paper's three weathers, tiny images
//! (the scene is meant for `generate-benchmark --lidar-only`).
//!
//! Seeds below [`FIRST_SEED`] are not used: every threshold of the alignment is chosen on one set
//! of these towns and checked on another (`align/README.md`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{RouteConfig, SceneConfig};

/// The first seed `bench towns` draws from (the presets use seeds 3-42).
pub const FIRST_SEED: u64 = 1000;

/// The scene of random town `seed`.
pub fn random_scene(seed: u64) -> SceneConfig {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a6e_5f74_6f77_6e73);
    let mut s = SceneConfig {
        name: format!("town-{seed}"),
        seed,
        fps: if rng.random_bool(0.5) { 5.0 } else { 10.0 },
        weathers: vec![
            "wet_noon".into(),
            "soft_rain_noon".into(),
            "wet_cloudy_sunset".into(),
        ],
        ..SceneConfig::default()
    };
    let bx = rng.random_range(3..=6u32);
    let by = rng.random_range(2..=4u32);
    let t = &mut s.town;
    t.blocks = [bx, by];
    t.road_width_m = rng.random_range(10.0..18.0);
    t.sidewalk_width_m = rng.random_range(1.5..3.5);
    t.building_depth_m = [8.0, rng.random_range(10.0..16.0)];
    let min_block = t.road_width_m + 2.0 * t.sidewalk_width_m + 2.0 * t.building_depth_m[1] + 2.0;
    t.block_size_m = [
        rng.random_range(min_block.max(40.0)..min_block.max(40.0) + 40.0),
        rng.random_range(min_block.max(40.0)..min_block.max(40.0) + 30.0),
    ];
    let lo = rng.random_range(5.0..10.0);
    t.building_height_m = [lo, lo + rng.random_range(6.0..20.0)];
    let w = rng.random_range(6.0..10.0);
    t.building_width_m = [w, w + rng.random_range(4.0..12.0)];
    // Regular street furniture is what makes a street repeat along itself.
    t.lights_per_100m = rng.random_range(2.0..8.0);
    t.trees_per_100m = rng.random_range(0.0..10.0);
    t.parked_cars_per_100m = rng.random_range(0.0..12.0);
    t.clutter_per_100m = rng.random_range(0.0..10.0);
    t.facade_textures = rng.random_range(3..=10);
    t.texture_px_per_m = 8.0;
    s.render.width = 32;
    s.render.height = 32;
    s.render.spp = 1;
    s.recording.image_every = 0;
    let m = &mut s.motion;
    let v = rng.random_range(5.0..9.0);
    m.speed_mps = [v, v + rng.random_range(1.0..4.0)];
    let lat = rng.random_range(0.3..2.2);
    m.lateral_offset_m = [-lat, lat];
    m.lateral_period_m = rng.random_range(40.0..140.0);
    m.lane_offset_m = rng.random_range(2.0..(0.5 * t.road_width_m - 1.0).max(2.5));
    m.max_frames = 0;
    let (bsx, bsy) = (t.block_size_m[0], t.block_size_m[1]);
    // The edge street: along x = 0 or x = bx (buildings on the inner side only), the whole way.
    let edge_x = if rng.random_bool(0.5) { 0 } else { bx };
    let (a, b) = if rng.random_bool(0.5) {
        (0, by)
    } else {
        (by, 0)
    };
    let edge = RouteConfig {
        name: "edge".into(),
        split: "test".into(),
        waypoints: vec![[edge_x, a], [edge_x, b]],
        start_m: 10.0,
        length_m: fit(&mut rng, f64::from(by) * bsy, 10.0, 50.0..90.0),
    };
    // A corridor: an inner street across the whole town along x.
    let cy = rng.random_range(1..by.max(2));
    let corridor = RouteConfig {
        name: "corridor".into(),
        split: "train".into(),
        waypoints: vec![[0, cy], [bx, cy]],
        start_m: 20.0,
        length_m: fit(&mut rng, f64::from(bx) * bsx, 20.0, 60.0..100.0),
    };
    // A drive with two turns through the inside.
    let tx = rng.random_range(1..bx);
    let turns = RouteConfig {
        name: "turns".into(),
        split: "val".into(),
        waypoints: vec![[tx, 0], [tx, cy], [tx + 1, cy], [tx + 1, by]],
        start_m: 20.0,
        length_m: fit(&mut rng, f64::from(by) * bsy + bsx, 20.0, 60.0..100.0),
    };
    // A short drive.
    let sx = rng.random_range(1..bx);
    let short = RouteConfig {
        name: "short".into(),
        split: "test".into(),
        waypoints: vec![[sx, 0], [sx, by]],
        start_m: 20.0,
        length_m: fit(&mut rng, f64::from(by) * bsy, 20.0, 20.0..35.0),
    };
    s.routes = vec![edge, corridor, turns, short];
    s
}

/// A route's length drawn from `range`, at most what its waypoint path of `path_m` holds after
/// its start.
fn fit(rng: &mut ChaCha8Rng, path_m: f64, start: f64, range: std::ops::Range<f64>) -> f64 {
    rng.random_range(range).min(path_m - start - 5.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every random town is a valid scene with an edge route along the grid's border.
    #[test]
    fn random_towns_are_valid_scenes() {
        for seed in FIRST_SEED..FIRST_SEED + 40 {
            let s = random_scene(seed);
            s.validate(std::path::Path::new("random.toml"))
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            let edge = &s.routes[0];
            let x = edge.waypoints[0][0];
            assert!(x == 0 || x == s.town.blocks[0], "seed {seed}: {edge:?}");
            assert_eq!(s, random_scene(seed), "seed {seed} is not deterministic");
        }
        assert_ne!(random_scene(FIRST_SEED), random_scene(FIRST_SEED + 1));
    }
}
