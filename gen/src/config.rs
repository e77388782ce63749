//! The scene file: a typed configuration with defaults in code; the TOML file only overrides.
//!
//! Unknown keys are rejected (naming the file, the key and its line), values are range-checked, and
//! referenced files (weathers, extra textures) must exist. The fully resolved configuration is
//! written beside every dataset as `scene.toml`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::weather::Weather;
use crate::{GenError, Result};

mod checks;

/// Upper limits of the scene values that size memory or time.
pub const MAX_FPS: f64 = 1000.0;
pub const MAX_BLOCKS: u32 = 64;
pub const MAX_FRAMES: usize = 100_000;
pub const MAX_SPP: u32 = 65_536;
pub const MAX_BOUNCES: u32 = 64;
pub const MAX_BLOCK_SIZE_M: f64 = 1000.0;

/// Between the route and the weather in a sequence name (`east__wet_noon`); route and weather
/// names may not hold it, so that no two drives share a name.
pub const SEQUENCE_SEPARATOR: &str = "__";

/// A whole scene: town, render settings, rig, weathers and routes.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    pub name: String,
    pub seed: u64,
    pub fps: f64,
    pub town: TownConfig,
    pub render: RenderConfig,
    pub rig: RigConfig,
    pub motion: MotionConfig,
    pub recording: RecordingConfig,
    /// Weather names; each is `weather/<name>.toml` next to the scene file, unless given inline
    /// in `[weather_defs.<name>]`.
    pub weathers: Vec<String>,
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub weather_defs: std::collections::BTreeMap<String, Weather>,
    pub routes: Vec<RouteConfig>,
    /// The lidars of the rig (default: a push-broom 2D scanner and a 32-ring spinning one).
    pub lidars: Vec<crate::lidar::LidarConfig>,
    pub odometry: crate::odometry::OdometryConfig,
    pub pairs: PairsConfig,
    /// Small emissive spheres at known world points (for checking the camera model).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub markers: Vec<MarkerConfig>,
}

/// The procedural town: a grid of blocks separated by streets.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TownConfig {
    /// Blocks along x and y.
    pub blocks: [u32; 2],
    /// Block size (x, y) in metres, street to street (centre lines).
    pub block_size_m: [f64; 2],
    pub road_width_m: f64,
    pub sidewalk_width_m: f64,
    /// Building height range, metres.
    pub building_height_m: [f64; 2],
    /// Building frontage range along the street, metres.
    pub building_width_m: [f64; 2],
    /// Building depth range away from the street, metres.
    pub building_depth_m: [f64; 2],
    /// Street lights per 100 m of street side.
    pub lights_per_100m: f64,
    pub trees_per_100m: f64,
    pub parked_cars_per_100m: f64,
    /// Small clutter (bins, bollards) per 100 m of street side.
    pub clutter_per_100m: f64,
    /// Number of procedural facade textures.
    pub facade_textures: u32,
    /// Extra facade textures (8-bit PNG), paths relative to the scene file.
    pub extra_facade_textures: Vec<PathBuf>,
    /// Texture resolution in pixels per metre.
    pub texture_px_per_m: f64,
}

/// Open Image Denoise's filter quality (its `quality` parameter).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum DenoiseQuality {
    #[default]
    Fast,
    Balanced,
    High,
}

impl DenoiseQuality {
    pub const ALL: [DenoiseQuality; 3] = [
        DenoiseQuality::Fast,
        DenoiseQuality::Balanced,
        DenoiseQuality::High,
    ];

    /// The name the worker hands to Open Image Denoise (and the scene file's spelling).
    pub fn name(self) -> &'static str {
        match self {
            DenoiseQuality::Fast => "fast",
            DenoiseQuality::Balanced => "balanced",
            DenoiseQuality::High => "high",
        }
    }

    /// The quality of that name.
    pub fn from_name(name: &str) -> Option<DenoiseQuality> {
        Self::ALL.into_iter().find(|q| q.name() == name)
    }
}

/// Image and render settings shared by all cameras.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    pub width: u32,
    pub height: u32,
    pub hfov_deg: f64,
    pub spp: u32,
    /// Denoise every image (Intel Open Image Denoise, RT filter with albedo and normal passes,
    /// before fog, precipitation and tone mapping); depth is never touched.
    pub denoise: bool,
    /// Open Image Denoise's `quality` (`fast`, `balanced` or `high`); `fast` takes half the
    /// filter time of `high` for 0.4 dB less (smoke, `relockit bench render`; see the README).
    pub denoise_quality: DenoiseQuality,
    /// Path-tracer bounce limit.
    pub max_bounces: u32,
    /// Russian roulette from this path depth on (Mitsuba's `rr_depth`; 1 = the camera ray's
    /// hit). Unbiased: it changes the noise and the time, not the converged image. 3 (with
    /// denoising) renders in 0.74x the time of Mitsuba's default 5 (smoke, `relockit bench render`).
    pub rr_depth: u32,
    /// Depth beyond this is stored as invalid, metres (at most 255 with the default scale).
    pub max_depth_m: f64,
    pub depth_scale: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RigConfig {
    pub cameras: Vec<CameraMountConfig>,
}

/// One camera of the rig, mounted on the vehicle (x forward, y left, z up).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraMountConfig {
    pub name: String,
    pub position_m: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default)]
    pub pitch_deg: f64,
    #[serde(default)]
    pub roll_deg: f64,
}

/// How sequences of one route differ: speed, lateral offset and jitter.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    /// Speed range, m/s; each sequence draws one.
    pub speed_mps: [f64; 2],
    /// Lateral offset range from the lane centre, metres. With `lateral_period_m > 0` every drive
    /// sweeps the whole range along the route (a sinusoid of that period with its own phase), so
    /// that two drives of a route are sometimes close and sometimes far apart; with 0 each drive
    /// keeps one offset drawn from the range.
    pub lateral_offset_m: [f64; 2],
    pub lateral_period_m: f64,
    /// Lane centre, right of the street centre line, metres.
    pub lane_offset_m: f64,
    /// Amplitude of the slow lane wander, metres.
    pub wander_m: f64,
    /// Amplitude of roll and pitch jitter, degrees.
    pub roll_pitch_jitter_deg: f64,
    /// Radius of the rounded corners at turns, metres.
    pub turn_radius_m: f64,
    /// At most this many frames per sequence (0 = drive the whole route).
    pub max_frames: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingConfig {
    /// Log the images of every n-th frame to the Rerun recording (0 = no images).
    pub image_every: usize,
}

/// A route along the streets; every weather drives it once.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RouteConfig {
    pub name: String,
    /// `train`, `val` or `test`.
    pub split: String,
    /// Intersections `[i, j]` (0..=blocks) visited in order; consecutive ones share a street.
    pub waypoints: Vec<[u32; 2]>,
    /// Where along the waypoint path the route starts, metres.
    #[serde(default)]
    pub start_m: f64,
    /// Route length, metres (0 = to the end of the waypoint path).
    #[serde(default)]
    pub length_m: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MarkerConfig {
    pub position_m: [f64; 3],
    pub radius_m: f64,
    /// Emitted radiance, linear RGB.
    #[serde(default = "default_marker_radiance")]
    pub radiance: [f64; 3],
}

fn default_marker_radiance() -> [f64; 3] {
    [0.9, 0.05, 0.05]
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            name: "unnamed".into(),
            seed: 0,
            fps: 10.0,
            town: TownConfig::default(),
            render: RenderConfig::default(),
            rig: RigConfig::default(),
            motion: MotionConfig::default(),
            recording: RecordingConfig::default(),
            weathers: vec!["clear_noon".into()],
            weather_defs: Default::default(),
            routes: Vec::new(),
            lidars: vec![
                crate::lidar::LidarConfig::default_pushbroom(),
                crate::lidar::LidarConfig::default_spinning(),
            ],
            odometry: Default::default(),
            pairs: Default::default(),
            markers: Vec::new(),
        }
    }
}

impl Default for TownConfig {
    fn default() -> Self {
        TownConfig {
            blocks: [3, 2],
            block_size_m: [60.0, 50.0],
            road_width_m: 12.0,
            sidewalk_width_m: 2.5,
            building_height_m: [7.0, 22.0],
            building_width_m: [8.0, 18.0],
            building_depth_m: [8.0, 14.0],
            lights_per_100m: 4.0,
            trees_per_100m: 5.0,
            parked_cars_per_100m: 4.0,
            clutter_per_100m: 6.0,
            facade_textures: 8,
            extra_facade_textures: Vec::new(),
            texture_px_per_m: 32.0,
        }
    }
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            width: 128,
            height: 128,
            hfov_deg: 90.0,
            spp: 16,
            denoise: true,
            denoise_quality: DenoiseQuality::default(),
            max_bounces: 5,
            rr_depth: 3,
            max_depth_m: 200.0,
            depth_scale: relockit_core::depth::DEFAULT_DEPTH_SCALE,
        }
    }
}

impl Default for RigConfig {
    /// Six cameras in different directions, not only yaw: pitched, and two rolled.
    fn default() -> Self {
        let cam = |name: &str, p: [f64; 3], yaw: f64, pitch: f64, roll: f64| CameraMountConfig {
            name: name.into(),
            position_m: p,
            yaw_deg: yaw,
            pitch_deg: pitch,
            roll_deg: roll,
        };
        RigConfig {
            cameras: vec![
                cam("front", [1.8, 0.0, 1.6], 0.0, -5.0, 0.0),
                cam("front_left", [1.6, 0.5, 1.6], 50.0, 5.0, 4.0),
                cam("front_right", [1.6, -0.5, 1.6], -50.0, 5.0, -4.0),
                cam("left", [0.5, 0.8, 1.7], 95.0, 12.0, 0.0),
                cam("right", [0.5, -0.8, 1.7], -95.0, 12.0, 0.0),
                cam("rear", [-1.0, 0.0, 1.6], 180.0, -8.0, 0.0),
            ],
        }
    }
}

impl Default for MotionConfig {
    fn default() -> Self {
        MotionConfig {
            speed_mps: [6.0, 10.0],
            lateral_offset_m: [-0.7, 0.7],
            lateral_period_m: 40.0,
            lane_offset_m: 2.2,
            wander_m: 0.15,
            roll_pitch_jitter_deg: 0.6,
            turn_radius_m: 9.0,
            max_frames: 0,
        }
    }
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig { image_every: 1 }
    }
}

/// A scene file loaded and checked, with its weathers resolved.
#[derive(Clone, Debug)]
pub struct LoadedScene {
    pub path: PathBuf,
    pub config: SceneConfig,
    /// `(name, weather)` in the order of `config.weathers`.
    pub weathers: Vec<(String, Weather)>,
    /// Extra facade textures, resolved to absolute paths.
    pub extra_textures: Vec<PathBuf>,
}

impl SceneConfig {
    /// The weather of the reference sequences: `pairs.reference_weather`, else the first weather.
    pub fn reference_weather(&self) -> &str {
        if self.pairs.reference_weather.is_empty() {
            self.weathers.first().map_or("", String::as_str)
        } else {
            &self.pairs.reference_weather
        }
    }

    /// Parses TOML; errors name `path`.
    pub fn from_toml(path: &Path, text: &str) -> Result<SceneConfig> {
        toml::from_str(text).map_err(|e| GenError::Scene {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })
    }

    /// The resolved configuration as TOML (weathers inlined in `weather_defs`).
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self)
            .map_err(|e| GenError::Other(format!("cannot serialise the scene: {e}")))
    }
}

/// Reads, parses and checks a scene file, resolving its weathers and texture paths.
pub fn load_scene(path: &Path) -> Result<LoadedScene> {
    let text = std::fs::read_to_string(path).map_err(|e| GenError::Scene {
        path: path.to_path_buf(),
        msg: format!("cannot read the scene file: {e}"),
    })?;
    let mut config = SceneConfig::from_toml(path, &text)?;
    config.validate(path)?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut weathers = Vec::new();
    for name in &config.weathers {
        let weather = match config.weather_defs.get(name) {
            Some(w) => w.clone(),
            None => crate::weather::load_weather(dir, name).map_err(|e| GenError::Scene {
                path: path.to_path_buf(),
                msg: e.to_string(),
            })?,
        };
        weather.validate().map_err(|msg| GenError::Scene {
            path: path.to_path_buf(),
            msg: format!("weather {name:?}: {msg}"),
        })?;
        weathers.push((name.clone(), weather));
    }
    // The resolved config carries its weathers inline, so it reproduces the dataset on its own.
    config.weather_defs = weathers.iter().cloned().collect();
    let mut extra_textures = Vec::new();
    for tex in &config.town.extra_facade_textures {
        let p = dir.join(tex);
        let img = image::open(&p).map_err(|e| GenError::Scene {
            path: path.to_path_buf(),
            msg: format!("extra facade texture {}: {e}", p.display()),
        })?;
        if img.width() < 4 || img.height() < 4 {
            return Err(GenError::Scene {
                path: path.to_path_buf(),
                msg: format!("extra facade texture {} is smaller than 4x4", p.display()),
            });
        }
        extra_textures.push(p.canonicalize().unwrap_or(p));
    }
    Ok(LoadedScene {
        path: path.to_path_buf(),
        config,
        weathers,
        extra_textures,
    })
}

/// How pairs are chosen (`[pairs]` in the scene file).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PairsConfig {
    /// Pair every ordered combination of two different weathers on a route (the paper's protocol:
    /// tracking "only across sequences with a different weather condition"). Off: only
    /// `reference_weather` -> every other weather.
    pub all_weather_pairs: bool,
    /// The weather of the reference sequences when `all_weather_pairs` is off (default: the first
    /// weather).
    pub reference_weather: String,
    /// Use every n-th query frame.
    pub query_every: usize,
    /// Also pair a query camera with reference cameras whose optical axes are within
    /// `cross_camera_max_angle_deg` of its own.
    pub cross_camera: bool,
    pub cross_camera_max_angle_deg: f64,
    /// Write the test split without poses; the ground truth goes to `ground_truth/test.csv`.
    pub withhold_test: bool,
    /// Skip query frames whose nearest reference frame (vehicle positions) is farther than this,
    /// metres: where one drive went farther along the route than the reference.
    pub max_distance_m: f64,
}

impl Default for PairsConfig {
    fn default() -> Self {
        PairsConfig {
            all_weather_pairs: true,
            reference_weather: String::new(),
            query_every: 1,
            cross_camera: false,
            cross_camera_max_angle_deg: 60.0,
            withhold_test: false,
            max_distance_m: 4.0,
        }
    }
}
