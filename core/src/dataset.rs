//! The on-disk benchmark format: its folder layout, the `benchmark.json` manifest, and a typed
//! reader that checks what it reads.
//!
//! ```text
//! <root>/benchmark.json                         manifest (this module's `Manifest`)
//! <root>/scene.toml                             the fully resolved scene configuration
//! <root>/scene/meshes/<group>.ply               the scene geometry (world frame), one file per material group
//! <root>/scene/textures/<name>.png              textures the meshes use
//! <root>/sequences/<seq>/poses.txt              TUM, world_from_vehicle, one line per frame
//! <root>/sequences/<seq>/<cam>/rgb/NNNNNN.png   8-bit sRGB
//! <root>/sequences/<seq>/<cam>/depth/NNNNNN.png 16-bit z-depth, value = metres * depth_scale
//! <root>/sequences/<seq>/odometry.txt           TUM, odom_from_vehicle (simulated drifting VO)
//! <root>/sequences/<seq>/lidar/<l>/NNNNNN.ply   lidar scans in the lidar frame (x y z intensity ring)
//! <root>/sequences/<seq>/lidar/<l>/timestamps.txt  `index timestamp_s` per scan
//! <root>/sequences/<seq>/lidar/<l>/poses_gt.txt    ground-truth world_from_vehicle per scan (TUM)
//! <root>/pairs/<split>.csv                      relocalization pairs (`relockit_core::pairs`)
//! <root>/ground_truth/<split>.csv               the poses of a withheld split
//! <root>/recording.rrd                          Rerun recording (recording-shard-I-of-N.rrd per shard)
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::depth::{DepthMap, read_depth_png};
use crate::image_io::read_rgb_png;
use crate::pose_io::{StampedPose, read_tum};
use crate::{Error, Result, Rig, RigCamera, atomic};

/// The manifest format this build reads and writes.
/// `RendererInfo::name` of a benchmark generated without images (`generate-benchmark
/// --lidar-only`): lidar, odometry, poses and pairs only.
pub const NO_RENDERER: &str = "none";

pub const FORMAT_VERSION: u32 = 1;

/// `benchmark.json`: everything needed to interpret the dataset.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format_version: u32,
    pub tool: ToolInfo,
    pub renderer: RendererInfo,
    pub scene: SceneInfo,
    /// Stored depth value per metre (`value = z * depth_scale`).
    pub depth_scale: f64,
    /// Depths beyond this are stored as 0 (invalid), metres.
    pub max_depth_m: f64,
    pub fps: f64,
    pub weathers: Vec<WeatherInfo>,
    pub rig: RigInfo,
    pub sequences: Vec<SequenceInfo>,
    /// Split name (`train`, `val`, `test`) to the sequences recorded in it.
    pub splits: BTreeMap<String, Vec<String>>,
    /// The lidars of the rig; scans in `sequences/<seq>/lidar/<name>/`.
    #[serde(default)]
    pub lidars: Vec<LidarInfo>,
    /// The drift model of `sequences/<seq>/odometry.txt`.
    #[serde(default)]
    pub odometry: Option<OdometryInfo>,
    /// The weather of the reference sequences of the relocalization pairs.
    #[serde(default)]
    pub reference_weather: String,
    /// Relocalization pairs per split.
    #[serde(default)]
    pub pairs: BTreeMap<String, PairStats>,
}

/// The kind of scanner.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LidarKind {
    /// A 2D line scanner swept by the vehicle's motion (the paper's lidar).
    Pushbroom,
    /// A rotating multi-ring 3D scanner.
    Spinning,
}

/// A lidar as stored in the manifest.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LidarInfo {
    pub name: String,
    pub kind: LidarKind,
    pub rate_hz: f64,
    pub max_range_m: f64,
    pub range_noise_m: f64,
    /// Beams per scan line (push-broom) or rings (spinning).
    pub beams: u32,
    #[serde(with = "crate::pose::serde_pose")]
    pub vehicle_from_lidar: crate::pose::Pose,
}

/// The simulated odometry's noise.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct OdometryInfo {
    /// `odom_from_vehicle`, TUM, one line per frame, starting at identity.
    pub file: String,
    pub translation_noise: f64,
    pub rotation_noise_deg_per_m: f64,
    #[serde(default)]
    pub scale_bias: f64,
    #[serde(default)]
    pub scale_walk_per_sqrt_m: f64,
}

/// What a split's pairs file holds.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PairStats {
    pub file: String,
    pub count: usize,
    /// Poses withheld (in `ground_truth/<split>.csv`, not in `file`).
    pub withheld: bool,
    pub mean_distance_m: f64,
    pub median_distance_m: f64,
    pub mean_rotation_deg: f64,
    pub median_rotation_deg: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ToolInfo {
    pub name: String,
    pub version: String,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RendererInfo {
    pub name: String,
    pub version: String,
    pub drjit_version: String,
    pub variant: String,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SceneInfo {
    pub name: String,
    pub seed: u64,
    /// The resolved scene configuration, relative to the root.
    pub config: String,
    /// Mesh files (relative to the root) by material group.
    pub meshes: BTreeMap<String, String>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct WeatherInfo {
    pub name: String,
    pub description: String,
}

/// The rig as stored: `Rig` with a serde form that compares exactly.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RigInfo(pub Rig);

impl PartialEq for RigInfo {
    fn eq(&self, other: &Self) -> bool {
        serde_json::to_string(self).ok() == serde_json::to_string(other).ok()
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SequenceInfo {
    pub name: String,
    pub weather: String,
    pub route: String,
    pub split: String,
    pub num_frames: usize,
}

/// Paths inside a benchmark folder.
#[derive(Clone, Debug)]
pub struct Layout {
    pub root: PathBuf,
}

impl Layout {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Layout { root: root.into() }
    }
    pub fn manifest(&self) -> PathBuf {
        self.root.join("benchmark.json")
    }
    pub fn scene_config(&self) -> PathBuf {
        self.root.join("scene.toml")
    }
    pub fn meshes_dir(&self) -> PathBuf {
        self.root.join("scene").join("meshes")
    }
    pub fn textures_dir(&self) -> PathBuf {
        self.root.join("scene").join("textures")
    }
    pub fn sequence_dir(&self, seq: &str) -> PathBuf {
        self.root.join("sequences").join(seq)
    }
    pub fn poses(&self, seq: &str) -> PathBuf {
        self.sequence_dir(seq).join("poses.txt")
    }
    pub fn odometry(&self, seq: &str) -> PathBuf {
        self.sequence_dir(seq).join("odometry.txt")
    }
    pub fn lidar_dir(&self, seq: &str, lidar: &str) -> PathBuf {
        self.sequence_dir(seq).join("lidar").join(lidar)
    }
    /// Scan `index` of a lidar, PLY in the lidar frame.
    pub fn lidar_scan(&self, seq: &str, lidar: &str, index: usize) -> PathBuf {
        self.lidar_dir(seq, lidar).join(format!("{index:06}.ply"))
    }
    /// `index timestamp` per scan.
    pub fn lidar_timestamps(&self, seq: &str, lidar: &str) -> PathBuf {
        self.lidar_dir(seq, lidar).join("timestamps.txt")
    }
    /// Ground-truth `world_from_vehicle` at each scan time (TUM); alignment must not use it.
    pub fn lidar_gt_poses(&self, seq: &str, lidar: &str) -> PathBuf {
        self.lidar_dir(seq, lidar).join("poses_gt.txt")
    }
    pub fn pairs(&self, split: &str) -> PathBuf {
        self.root.join("pairs").join(format!("{split}.csv"))
    }
    pub fn withheld_truth(&self, split: &str) -> PathBuf {
        self.root.join("ground_truth").join(format!("{split}.csv"))
    }
    pub fn rgb_dir(&self, seq: &str, cam: &str) -> PathBuf {
        self.sequence_dir(seq).join(cam).join("rgb")
    }
    pub fn depth_dir(&self, seq: &str, cam: &str) -> PathBuf {
        self.sequence_dir(seq).join(cam).join("depth")
    }
    pub fn rgb(&self, seq: &str, cam: &str, frame: usize) -> PathBuf {
        self.rgb_dir(seq, cam).join(frame_file(frame))
    }
    pub fn depth(&self, seq: &str, cam: &str, frame: usize) -> PathBuf {
        self.depth_dir(seq, cam).join(frame_file(frame))
    }
    /// The recording of the whole run, or of shard `index` of `count`.
    pub fn recording(&self, shard: Option<(usize, usize)>) -> PathBuf {
        match shard {
            Some((i, n)) if n > 1 => self.root.join(format!("recording-shard-{i}-of-{n}.rrd")),
            _ => self.root.join("recording.rrd"),
        }
    }
}

impl Layout {
    /// Whether a top-level entry `name` of a benchmark folder is one relockit writes (the dataset
    /// itself, what later stages add to it, temporary files of atomic writes and renders).
    pub fn is_own_entry(name: &str) -> bool {
        const OWN: [&str; 14] = [
            "benchmark.json",
            "scene.toml",
            "scene",
            "sequences",
            "pairs",
            "ground_truth",
            "logs",
            ".tmp",
            "alignment",
            // `reproduce`'s alignment with exact-truth correspondences (its truth run).
            "alignment-truth",
            "training",
            "evaluation",
            "lidar_odometry",
            "recording.rrd",
        ];
        OWN.contains(&name)
            || (name.starts_with("recording")
                && (name.ends_with(".rrd") || name.ends_with(".rrd.partial")))
            || (name.starts_with('.') && name.contains(".tmp-"))
            // A run claiming the folder writes its manifest under this name for an instant
            // (`gen`'s `check_existing`): a run started beside it must not take it for a
            // foreign file.
            || name.starts_with("benchmark.json.claim-")
    }
}

/// `NNNNNN.png` for frame `frame`.
pub fn frame_file(frame: usize) -> String {
    format!("{frame:06}.png")
}

impl Manifest {
    /// Reads and checks `benchmark.json`.
    pub fn read(path: &Path) -> Result<Manifest> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| Error::format(path, format!("not a relockit manifest: {e}")))?;
        if m.format_version != FORMAT_VERSION {
            return Err(Error::format(
                path,
                format!(
                    "format version {} but this relockit reads version {FORMAT_VERSION}",
                    m.format_version
                ),
            ));
        }
        if !(m.depth_scale.is_finite() && m.depth_scale > 0.0) {
            return Err(Error::format(path, "depth_scale must be a positive number"));
        }
        m.check_names().map_err(|e| Error::format(path, e))?;
        for c in &m.rig.0.cameras {
            if !c.intrinsics.is_valid() {
                return Err(Error::format(
                    path,
                    format!("camera {}: invalid intrinsics", c.name),
                ));
            }
        }
        Ok(m)
    }

    /// Every name that becomes a path or a CSV field follows [`crate::names::check`].
    pub fn check_names(&self) -> std::result::Result<(), String> {
        use crate::names::check;
        for s in &self.sequences {
            check("sequence", &s.name)?;
            check("weather", &s.weather)?;
            check("route", &s.route)?;
            check("split", &s.split)?;
        }
        for c in &self.rig.0.cameras {
            check("camera", &c.name)?;
        }
        for l in &self.lidars {
            check("lidar", &l.name)?;
        }
        for (split, seqs) in &self.splits {
            check("split", split)?;
            for s in seqs {
                check("sequence", s)?;
            }
        }
        for split in self.pairs.keys() {
            check("split", split)?;
        }
        Ok(())
    }

    /// Writes the manifest atomically as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| Error::Other(e.to_string()))?;
        atomic::write_bytes(path, format!("{text}\n").as_bytes())
    }

    pub fn sequence(&self, name: &str) -> Option<&SequenceInfo> {
        self.sequences.iter().find(|s| s.name == name)
    }

    pub fn rig(&self) -> &Rig {
        &self.rig.0
    }
}

/// A benchmark opened for reading.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub layout: Layout,
    pub manifest: Manifest,
}

impl Dataset {
    /// Opens the benchmark at `root` by reading its manifest.
    pub fn open(root: impl Into<PathBuf>) -> Result<Dataset> {
        let layout = Layout::new(root);
        let manifest = Manifest::read(&layout.manifest())?;
        Ok(Dataset { layout, manifest })
    }

    /// A camera of the rig by name (an error naming the manifest when there is none).
    pub fn camera(&self, cam: &str) -> Result<&RigCamera> {
        self.manifest.rig().camera(cam).ok_or_else(|| {
            Error::format(
                self.layout.manifest(),
                format!("no camera named {cam:?} in the rig"),
            )
        })
    }

    /// The ground-truth `world_from_vehicle` poses of a sequence, one per frame.
    pub fn poses(&self, seq: &str) -> Result<Vec<StampedPose>> {
        let info = self.manifest.sequence(seq).ok_or_else(|| {
            Error::format(self.layout.manifest(), format!("no sequence named {seq:?}"))
        })?;
        let path = self.layout.poses(seq);
        let poses = read_tum(&path)?;
        if poses.len() != info.num_frames {
            return Err(Error::format(
                &path,
                format!(
                    "{} poses but the manifest says {} frames",
                    poses.len(),
                    info.num_frames
                ),
            ));
        }
        Ok(poses)
    }

    /// The RGB image of a frame, checked against the camera's resolution.
    pub fn rgb(&self, seq: &str, cam: &str, frame: usize) -> Result<image::RgbImage> {
        let k = self.camera(cam)?.intrinsics;
        read_rgb_png(&self.layout.rgb(seq, cam, frame), Some((k.width, k.height)))
    }

    /// The z-depth of a frame in metres, checked against the camera's resolution.
    pub fn depth(&self, seq: &str, cam: &str, frame: usize) -> Result<DepthMap> {
        let k = self.camera(cam)?.intrinsics;
        read_depth_png(
            &self.layout.depth(seq, cam, frame),
            self.manifest.depth_scale,
            Some((k.width, k.height)),
        )
    }
}
