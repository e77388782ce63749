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

use re_sdk::RecordingStream;
use re_sdk_types::archetypes::{EncodedImage, Scalars};

use crate::{Error, Result};

/// The timeline of optimizer steps.
pub const STEP_TIMELINE: &str = "step";

pub struct TrainRecorder {
    rec: Option<RecordingStream>,
    partial: PathBuf,
    path: PathBuf,
}

fn err(e: impl std::fmt::Display) -> Error {
    Error::Other(format!("rerun: {e}"))
}

impl TrainRecorder {
    /// A recorder writing to `<run>/recording.rrd` (or one that does nothing when `enabled` is false).
    pub fn new(run: &Path, enabled: bool) -> Result<TrainRecorder> {
        let path = run.join("recording.rrd");
        let partial = run.join("recording.rrd.partial");
        let rec = if enabled {
            Some(relockit_core::viz::create_recording(
                &partial,
                "relockit-train",
            )?)
        } else {
            None
        };
        Ok(TrainRecorder { rec, partial, path })
    }

    /// Logs named scalars at `step`.
    pub fn scalars(&self, step: usize, values: &[(&str, f64)]) -> Result<()> {
        let Some(rec) = &self.rec else { return Ok(()) };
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
        let Some(rec) = &self.rec else { return Ok(()) };
        rec.set_time_sequence(STEP_TIMELINE, step as i64);
        rec.log(
            format!("train/features/{name}"),
            &EncodedImage::from_file_contents(png),
        )
        .map_err(err)
    }

    /// Closes the recording and gives it its final name.
    pub fn finish(self) -> Result<Option<PathBuf>> {
        let Some(rec) = self.rec else { return Ok(None) };
        relockit_core::viz::finish(rec)?;
        std::fs::rename(&self.partial, &self.path)
            .map_err(|e| relockit_core::Error::io(&self.path, e))?;
        Ok(Some(self.path))
    }
}

/// PNG bytes of an RGB image.
pub fn png_bytes(img: &image::RgbImage) -> Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| Error::Other(format!("PNG encoding: {e}")))?;
    Ok(out.into_inner())
}
