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

use relockit_core::viz::PartialRecording;

use crate::{Error, Result};

/// The timeline of optimizer steps.
pub const STEP_TIMELINE: &str = "step";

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
            Some(PartialRecording::create(
                &run.join("recording.rrd"),
                "relockit-train",
            )?)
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
