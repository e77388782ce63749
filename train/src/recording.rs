//! The Rerun recording of a training run (timeline `step`):
//!
//! ```text
//! train/loss/{total,positive,negative,gn}     Scalars, every step
//! train/lr                                    Scalars, every step
//! train/val/gn_distance_px                    Scalars, at every checkpoint (the best-checkpoint metric)
//! train/features/<k>                          EncodedImage: a validation pair of two weathers,
//!                                             RGB a | RGB b above, PCA of level-0 features below
//! ```
//!
//! The file is written as `recording.rrd.partial` and renamed to `recording.rrd` when the run ends;
//! a resumed run re-logs the metric history from `metrics.csv`.

use std::path::{Path, PathBuf};

use re_sdk_types::archetypes::{EncodedImage, Scalars};

use relockit_core::viewer::{Expect, Kind, Node};
use relockit_core::viz::{Look, PartialRecording};

use crate::{Error, Result};

/// The timeline of optimizer steps.
pub const STEP_TIMELINE: &str = "step";

/// Series colours: `(entity under train/, label, colour)`.
pub const SERIES: [(&str, &str, [u8; 3]); 7] = [
    ("loss/total", "total", [235, 70, 70]),
    ("loss/positive", "positive (contrastive)", [240, 160, 60]),
    ("loss/negative", "negative (contrastive)", [170, 110, 230]),
    ("loss/gn", "Gauss-Newton", [60, 200, 90]),
    ("val/total", "validation total", [240, 240, 240]),
    (
        "val/gn_distance_px",
        "GN distance on validation (px)",
        [80, 170, 240],
    ),
    ("lr", "learning rate", [220, 200, 80]),
];

fn colour(entity: &str) -> [u8; 3] {
    SERIES
        .iter()
        .find(|(e, _, _)| *e == entity)
        .map(|s| s.2)
        .unwrap_or([255, 255, 255])
}

/// The viewer layout of a training recording: the loss terms, the validation metric (the best
/// checkpoint's) and the learning rate as time series on `step`, beside the last picture of a
/// validation pair (its two RGB images above, the PCA of their level-0 features below).
pub fn viewer_layout() -> Node {
    let series = |name: &str, contents: &[&str], rgb: [u8; 3]| {
        Node::view(
            name,
            Kind::TimeSeries,
            "train",
            &contents
                .iter()
                .map(|c| format!("+ train/{c}"))
                .collect::<Vec<_>>(),
            // Validation may be a single checkpoint: one 4-point marker is 0.02 % of the view.
            Expect::Colour(rgb, 0.0001),
        )
    };
    Node::row(vec![
        (
            1.0,
            Node::column(vec![
                (
                    1.3,
                    series(
                        "loss terms (training) and validation loss",
                        &["loss/**", "val/total"],
                        colour("loss/total"),
                    ),
                ),
                (
                    1.0,
                    series(
                        "validation: GN distance (px), picks the best checkpoint",
                        &["val/gn_distance_px"],
                        colour("val/gn_distance_px"),
                    ),
                ),
                (0.7, series("learning rate", &["lr"], colour("lr"))),
            ]),
        ),
        (
            1.0,
            Node::view(
                "validation pair: RGB a | RGB b, PCA of their features below",
                Kind::Spatial2D,
                "train/features",
                &["+ $origin/**".to_owned()],
                Expect::Picture,
            ),
        ),
    ])
}

pub struct TrainRecorder {
    rec: Option<PartialRecording>,
}

fn err(e: impl std::fmt::Display) -> Error {
    Error::Other(format!("rerun: {e}"))
}

impl TrainRecorder {
    /// A recorder writing to `<run>/recording.rrd` (or one that does nothing when `enabled` is false).
    pub fn new(run: &Path, enabled: bool) -> Result<TrainRecorder> {
        let rec = if enabled {
            let part = PartialRecording::create(
                &run.join("recording.rrd"),
                "relockit-train",
                Look::new("train", &viewer_layout(), STEP_TIMELINE),
            )?;
            for (entity, label, rgb) in SERIES {
                // Validation comes once per checkpoint: markers too, so that a run with one
                // checkpoint still shows its value.
                relockit_core::viz::style_series(
                    &part.rec,
                    &format!("train/{entity}"),
                    rgb,
                    label,
                    entity.starts_with("val/"),
                )?;
            }
            Some(part)
        } else {
            None
        };
        Ok(TrainRecorder { rec })
    }

    /// Logs named scalars at `step`.
    pub fn scalars(&self, step: usize, values: &[(&str, f64)]) -> Result<()> {
        let Some(PartialRecording { rec, .. }) = &self.rec else {
            return Ok(());
        };
        rec.set_time_sequence(STEP_TIMELINE, step as i64);
        for (name, v) in values {
            if v.is_finite() {
                rec.log(format!("train/{name}"), &Scalars::new([*v]))
                    .map_err(err)?;
            }
        }
        Ok(())
    }

    /// Logs a PNG picture at `step`.
    pub fn picture(&self, step: usize, name: &str, png: Vec<u8>) -> Result<()> {
        let Some(PartialRecording { rec, .. }) = &self.rec else {
            return Ok(());
        };
        rec.set_time_sequence(STEP_TIMELINE, step as i64);
        rec.log(
            format!("train/features/{name}"),
            &EncodedImage::from_file_contents(png),
        )
        .map_err(err)
    }

    /// Closes the recording and gives it its final name.
    pub fn finish(self) -> Result<Option<PathBuf>> {
        self.rec
            .map(PartialRecording::finish)
            .transpose()
            .map_err(Error::from)
    }
}
