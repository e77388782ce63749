//! The evaluation's Rerun recording (timeline `pair` = pair index):
//!
//! ```text
//! eval/<method>/query            EncodedImage: the query image of the pair
//! eval/<method>/query/before     Points2D: reference points reprojected with the start (identity), red
//! eval/<method>/query/after      Points2D: ... with the tracked pose, green
//! eval/<method>/query/truth      Points2D: ... with the true pose, blue (small)
//! eval/<method>/translation_error_m   Scalars
//! ```

use std::path::Path;

use re_sdk_types::archetypes::{EncodedImage, Points2D, Scalars};
use relockit_core::dataset::Dataset;
use relockit_core::pairs::Pair;
use relockit_core::pose::{Pose, translation_error};
use relockit_core::viz::PartialRecording;

use crate::direct::{Reference, TrackResult};

pub struct EvalRecorder {
    rec: PartialRecording,
}

fn err(e: impl std::fmt::Display) -> String {
    format!("rerun: {e}")
}

impl EvalRecorder {
    pub fn new(out: &Path) -> Result<EvalRecorder, String> {
        let rec = PartialRecording::create(&out.join("recording.rrd"), "relockit-evaluate")
            .map_err(|e| e.to_string())?;
        Ok(EvalRecorder { rec })
    }

    #[allow(clippy::too_many_arguments)]
    pub fn log_pair(
        &mut self,
        ds: &Dataset,
        method: &str,
        p: &Pair,
        index: usize,
        reference: &Reference,
        t: &TrackResult,
        truth_refcam_from_querycam: &Pose,
    ) -> Result<(), String> {
        let rec = &self.rec.rec;
        rec.set_time_sequence("pair", index as i64);
        let base = format!("eval/{method}/query");
        let png = std::fs::read(
            ds.layout
                .rgb(&p.query_sequence, &p.query_camera, p.query_frame),
        )
        .map_err(|e| e.to_string())?;
        rec.log(base.as_str(), &EncodedImage::from_file_contents(png))
            .map_err(err)?;
        let cam = &reference.pyramid.cams[0];
        let pts = |pose: &Pose| crate::evaluate::reprojected(reference, pose, cam);
        let sets = [
            ("before", pts(&Pose::identity()), [230u8, 60, 60], 1.0f32),
            (
                "after",
                pts(&t.refcam_from_querycam.inverse()),
                [60, 220, 60],
                1.0,
            ),
            (
                "truth",
                pts(&truth_refcam_from_querycam.inverse()),
                [70, 110, 250],
                0.5,
            ),
        ];
        for (name, p2, color, radius) in sets {
            rec.log(
                format!("{base}/{name}"),
                &Points2D::new(p2).with_colors([color]).with_radii([radius]),
            )
            .map_err(err)?;
        }
        let te = translation_error(&t.refcam_from_querycam, truth_refcam_from_querycam);
        rec.log(
            format!("eval/{method}/translation_error_m"),
            &Scalars::new([te]),
        )
        .map_err(err)?;
        Ok(())
    }

    pub fn finish(self) -> Result<(), String> {
        self.rec.finish().map(|_| ()).map_err(|e| e.to_string())
    }
}
