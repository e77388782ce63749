//! The benchmark's task, as in GN-Net: for every ordered pair of sequences of one route recorded in
//! different weathers (or, with `all_weather_pairs = false`, the reference weather's sequence and
//! each other one), every query frame is paired with the nearest frame (vehicle positions) of the
//! reference sequence, same camera by default, with the ground-truth `refcam_from_querycam`.

use std::collections::BTreeMap;

use relockit_core::dataset::PairStats;
use relockit_core::pairs::Pair;

use crate::plan::Plan;

pub use crate::config::PairsConfig;

/// The pairs of every split (by split name), in a stable order.
pub fn build_pairs(
    plan: &Plan,
    cfg: &PairsConfig,
    reference_weather: &str,
) -> BTreeMap<String, Vec<Pair>> {
    let mut out: BTreeMap<String, Vec<Pair>> = BTreeMap::new();
    let step = cfg.query_every.max(1);
    for reference in plan
        .sequences
        .iter()
        .filter(|s| cfg.all_weather_pairs || s.info.weather == reference_weather)
    {
        for query in plan.sequences.iter().filter(|s| {
            s.info.route == reference.info.route && s.info.weather != reference.info.weather
        }) {
            for qf in (0..query.poses.len()).step_by(step) {
                let q = &query.poses[qf];
                let rf = (0..reference.poses.len())
                    .min_by(|&a, &b| {
                        let da =
                            (reference.poses[a].translation.vector - q.translation.vector).norm();
                        let db =
                            (reference.poses[b].translation.vector - q.translation.vector).norm();
                        da.total_cmp(&db)
                    })
                    .unwrap_or(0);
                let r = &reference.poses[rf];
                if (r.translation.vector - q.translation.vector).norm() > cfg.max_distance_m {
                    continue;
                }
                for qc in &plan.rig.cameras {
                    let world_from_querycam = q * qc.vehicle_from_cam;
                    for rc in &plan.rig.cameras {
                        let world_from_refcam = r * rc.vehicle_from_cam;
                        let same = rc.name == qc.name;
                        let axis_angle = (world_from_refcam.rotation * nalgebra::Vector3::z())
                            .angle(&(world_from_querycam.rotation * nalgebra::Vector3::z()))
                            .to_degrees();
                        if !(same
                            || cfg.cross_camera && axis_angle <= cfg.cross_camera_max_angle_deg)
                        {
                            continue;
                        }
                        out.entry(query.info.split.clone()).or_default().push(Pair {
                            ref_sequence: reference.info.name.clone(),
                            ref_frame: rf,
                            ref_camera: rc.name.clone(),
                            query_sequence: query.info.name.clone(),
                            query_frame: qf,
                            query_camera: qc.name.clone(),
                            refcam_from_querycam: Some(
                                world_from_refcam.inverse() * world_from_querycam,
                            ),
                        });
                    }
                }
            }
        }
    }
    out
}

fn mean_median(mut v: Vec<f64>) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (mean, median)
}

/// Count and relocalization distance/rotation statistics of a split.
pub fn stats(pairs: &[Pair], file: &str, withheld: bool) -> PairStats {
    let poses: Vec<_> = pairs
        .iter()
        .filter_map(|p| p.refcam_from_querycam)
        .collect();
    let (mean_distance_m, median_distance_m) =
        mean_median(poses.iter().map(|t| t.translation.vector.norm()).collect());
    let (mean_rotation_deg, median_rotation_deg) = mean_median(
        poses
            .iter()
            .map(|t| t.rotation.angle().to_degrees())
            .collect(),
    );
    PairStats {
        file: file.to_string(),
        count: pairs.len(),
        withheld,
        mean_distance_m,
        median_distance_m,
        mean_rotation_deg,
        median_rotation_deg,
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::*;

    /// The smoke scene's pairs: with `all_weather_pairs`, every ordered pair of different weathers
    /// on each route (3 weathers: 6), each query frame once per combination, every pair across
    /// weathers and within `max_distance_m`; without, only reference weather -> the others (2).
    #[test]
    fn every_ordered_weather_pair_of_a_route_is_paired() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/smoke.toml");
        let scene = crate::config::load_scene(&path).expect("smoke scene");
        let plan = crate::plan::build_plan(&scene, &[]).expect("plan");
        let weather = |seq: &str| {
            plan.sequences
                .iter()
                .find(|s| s.info.name == seq)
                .map(|s| s.info.weather.clone())
                .expect("sequence")
        };
        let reference = scene.config.reference_weather().to_string();
        for all in [true, false] {
            let cfg = PairsConfig {
                all_weather_pairs: all,
                ..PairsConfig::default()
            };
            let by_split = build_pairs(&plan, &cfg, &reference);
            assert_eq!(by_split.len(), 3, "{:?}", by_split.keys());
            for pairs in by_split.values() {
                let combos: BTreeSet<(&str, &str)> = pairs
                    .iter()
                    .map(|p| (p.ref_sequence.as_str(), p.query_sequence.as_str()))
                    .collect();
                assert_eq!(combos.len(), if all { 6 } else { 2 }, "{combos:?}");
                for (r, q) in &combos {
                    assert_ne!(weather(r), weather(q));
                    if !all {
                        assert_eq!(weather(r), reference);
                    }
                    // Each query image at most once per combination.
                    let frames: Vec<(usize, &str)> = pairs
                        .iter()
                        .filter(|p| {
                            (p.ref_sequence.as_str(), p.query_sequence.as_str()) == (*r, *q)
                        })
                        .map(|p| (p.query_frame, p.query_camera.as_str()))
                        .collect();
                    let unique: BTreeSet<&(usize, &str)> = frames.iter().collect();
                    assert_eq!(unique.len(), frames.len());
                }
                for p in pairs {
                    let t = p.refcam_from_querycam.expect("truth");
                    assert!(t.translation.vector.norm() <= cfg.max_distance_m + 2.0);
                }
            }
        }
    }

    /// The medium and paper presets plan (routes long enough, separate splits) and pair every
    /// ordered weather combination on every val and test route.
    #[test]
    fn medium_and_paper_presets_plan_and_pair() {
        for (name, routes) in [("medium", 6), ("paper", 9)] {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join(format!("../scenes/{name}.toml"));
            let scene = crate::config::load_scene(&path).expect("scene");
            assert_eq!(scene.config.routes.len(), routes, "{name}");
            let plan = crate::plan::build_plan(&scene, &[]).expect("plan");
            let pairs = build_pairs(&plan, &scene.config.pairs, scene.config.reference_weather());
            for split in ["val", "test"] {
                let combos: std::collections::BTreeSet<(&str, &str)> = pairs[split]
                    .iter()
                    .map(|p| (p.ref_sequence.as_str(), p.query_sequence.as_str()))
                    .collect();
                assert_eq!(combos.len(), 6 * routes / 3, "{name} {split}: {combos:?}");
            }
        }
    }
}
