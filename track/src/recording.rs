//! The evaluation's Rerun recording (timeline `pair` = pair index):
//!
//! ```text
//! eval/<method>/query            EncodedImage: the query image of the pair (direct methods)
//! eval/<method>/query/before     Points2D: reference points reprojected with the start (identity), red
//! eval/<method>/query/after      Points2D: ... with the tracked pose, green
//! eval/<method>/query/truth      Points2D: ... with the true pose, blue (small)
//! eval/<method>/translation_error_m   Scalars, every method (pairs with a finite error)
//! eval/cumulative                EncodedImage (static): the cumulative error curves
//! ```

use std::path::Path;

use re_sdk_types::archetypes::{EncodedImage, Points2D, Scalars};
use relockit_core::dataset::Dataset;
use relockit_core::pairs::Pair;
use relockit_core::pose::Pose;
use relockit_core::viewer::{Expect, Kind, Node};
use relockit_core::viz::{Look, PartialRecording};

use crate::direct::{Reference, TrackResult};
use crate::{Result, TrackError};

pub struct EvalRecorder {
    rec: PartialRecording,
}

fn err(e: impl std::fmt::Display) -> TrackError {
    TrackError::Recording(e.to_string())
}

/// The most reference points drawn per set on a query image.
const DRAWN_POINTS: usize = 400;

/// The timeline of pair indices.
pub const PAIR_TIMELINE: &str = "pair";

/// A method of the evaluation as the recording knows it.
#[derive(Clone, Debug)]
pub struct RecordedMethod {
    pub name: String,
    /// Direct tracking (gray, features): its query images and reprojected points are recorded.
    pub direct: bool,
}

/// The colour of each method's series: the plots' colour of its place in name order.
fn series_colour(methods: &[RecordedMethod], name: &str) -> [u8; 3] {
    let mut names: Vec<&str> = methods.iter().map(|m| m.name.as_str()).collect();
    names.sort_unstable();
    let k = names.iter().position(|n| *n == name).unwrap_or(0);
    crate::plot::method_colour(k)
}

/// The viewer layout of an evaluation recording: the query image of the selected pair with the
/// reference points reprojected at the start (red), the tracked pose (green) and the truth
/// (blue), one tab per direct method, beside the translation error per pair of every method and
/// the cumulative error curves. The timeline is `pair`.
pub fn viewer_layout(methods: &[RecordedMethod]) -> Node {
    let queries: Vec<Node> = methods
        .iter()
        .filter(|m| m.direct)
        .map(|m| {
            Node::view(
                &format!("{}: start (red), tracked (green), truth (blue)", m.name),
                Kind::Spatial2D,
                &format!("eval/{}/query", m.name),
                &["+ $origin/**".to_owned()],
                Expect::Picture,
            )
        })
        .collect();
    let errors = Node::view(
        "translation error per pair (m), failures left out",
        Kind::TimeSeries,
        "eval",
        &methods
            .iter()
            .map(|m| format!("+ eval/{}/translation_error_m", m.name))
            .collect::<Vec<_>>(),
        // The series overlap and hide each other (`identity` lay wholly under the others on
        // smoke; a method that tracks well draws along the axis, under the others' lines): the
        // check asks for a line's worth of the series' colours together.
        Expect::AnyColour(
            methods
                .iter()
                .map(|m| series_colour(methods, &m.name))
                .collect(),
            0.0001,
        ),
    );
    let curves = Node::view(
        "cumulative translation error",
        Kind::Spatial2D,
        "eval/cumulative",
        &["+ $origin".to_owned()],
        Expect::Picture,
    );
    let right = Node::column(vec![(1.0, errors), (1.2, curves)]);
    if queries.is_empty() {
        return right;
    }
    Node::row(vec![(1.0, Node::tabs(queries)), (1.0, right)])
}

impl EvalRecorder {
    pub fn new(out: &Path, methods: &[RecordedMethod]) -> Result<EvalRecorder> {
        let rec = PartialRecording::create(
            &out.join("recording.rrd"),
            "relockit-evaluate",
            Look::new("evaluate", &viewer_layout(methods), PAIR_TIMELINE),
        )?;
        for m in methods {
            let c = series_colour(methods, &m.name);
            relockit_core::viz::style_series(
                &rec.rec,
                &format!("eval/{}/translation_error_m", m.name),
                c,
                &m.name,
                false,
            )?;
        }
        Ok(EvalRecorder { rec })
    }

    /// The translation error of pair `index` (left out when infinite: a failed pair).
    pub fn log_error(&mut self, method: &str, index: usize, error_m: f64) -> Result<()> {
        if !error_m.is_finite() {
            return Ok(());
        }
        let rec = &self.rec.rec;
        rec.set_time_sequence(PAIR_TIMELINE, index as i64);
        rec.log(
            format!("eval/{method}/translation_error_m"),
            &Scalars::new([error_m]),
        )
        .map_err(err)
    }

    /// The cumulative curves (a PNG) for every time.
    pub fn log_curves(&mut self, png: &Path) -> Result<()> {
        let bytes = std::fs::read(png).map_err(|e| relockit_core::Error::io(png, e))?;
        self.rec
            .rec
            .log_static("eval/cumulative", &EncodedImage::from_file_contents(bytes))
            .map_err(err)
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
    ) -> Result<()> {
        let rec = &self.rec.rec;
        rec.set_time_sequence(PAIR_TIMELINE, index as i64);
        let base = format!("eval/{method}/query");
        let path = ds
            .layout
            .rgb(&p.query_sequence, &p.query_camera, p.query_frame);
        let png = std::fs::read(&path).map_err(|e| relockit_core::Error::io(&path, e))?;
        rec.log(base.as_str(), &EncodedImage::from_file_contents(png))
            .map_err(err)?;
        let cam = &reference.pyramid.cams[0];
        // At most DRAWN_POINTS of the reference points (evenly spread over the list), small, so
        // that the three sets and the image stay readable on small images.
        let stride = reference.points[0].len().div_ceil(DRAWN_POINTS).max(1);
        let pts = |pose: &Pose| reprojected(reference, pose, cam, stride);
        let sets = [
            ("before", pts(&Pose::identity()), [230u8, 60, 60], 0.6f32),
            (
                "after",
                pts(&t.refcam_from_querycam.inverse()),
                [60, 220, 60],
                0.6,
            ),
            (
                "truth",
                pts(&truth_refcam_from_querycam.inverse()),
                [70, 110, 250],
                0.4,
            ),
        ];
        for (name, p2, color, radius) in sets {
            rec.log(
                format!("{base}/{name}"),
                &Points2D::new(p2).with_colors([color]).with_radii([radius]),
            )
            .map_err(err)?;
        }
        Ok(())
    }

    pub fn finish(self) -> Result<()> {
        Ok(self.rec.finish().map(|_| ())?)
    }
}

/// Every `stride`-th reference point reprojected into the query image with
/// `querycam_from_refcam` (those in front of the camera).
pub fn reprojected(
    prep_ref: &Reference,
    querycam_from_refcam: &Pose,
    cam: &relockit_core::camera::PinholeCamera,
    stride: usize,
) -> Vec<[f32; 2]> {
    let pts = &prep_ref.points[0];
    let c0 = &prep_ref.pyramid.cams[0];
    (0..pts.len())
        .step_by(stride.max(1))
        .filter_map(|i| {
            let p = c0.unproject(&nalgebra::Point2::new(pts.u[i], pts.v[i]), pts.z[i]);
            cam.project(&(querycam_from_refcam * p))
                .map(|uv| [uv.x as f32, uv.y as f32])
        })
        .collect()
}
