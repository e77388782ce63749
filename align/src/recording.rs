//! The Rerun recording of an alignment (`alignment/<ref>__<query>/recording.rrd`):
//! ```text
//! align/<ref>__<query>/reference            Points3D, the accumulated reference cloud (reference vehicle frame)
//! align/<ref>__<query>/query_before         Points3D, the query cloud at the initial guess
//! align/<ref>__<query>/query_after          Points3D, the query cloud at the solution
//! align/<ref>__<query>/decision             TextLog, per pair: accepted or refused, and why (as poses.csv)
//! align/<ref>__<query>/translation_error_m  Scalars, per pair (timeline `frame` = query frame)
//! align/<ref>__<query>/fitness              Scalars, per pair
//! world/<seq>/trajectory                    LineStrips3D of both sequences (ground truth when known)
//! align/<ref>__<query>/correspondences/{reference,query}  EncodedImage + Points2D (first pairs)
//! ```

use std::path::Path;

use nalgebra::{Point3, Vector3};
use re_sdk_types::archetypes::{EncodedImage, Points2D, Points3D, Scalars};
use re_sdk_types::datatypes::Rgba32;
use relockit_core::dataset::Dataset;
use relockit_core::pose::Pose;
use relockit_core::viewer::{Expect, Kind, Node};
use relockit_core::viz;

use crate::grid::voxel_downsample;
use crate::register::FrameResult;
use crate::{AlignError, Result};

const MAX_IMAGE_PAIRS: usize = 3;

/// Colours of the reference cloud, the query cloud at the initial guess and at the solution.
pub const REFERENCE_RGB: [u8; 3] = [120, 120, 220];
pub const BEFORE_RGB: [u8; 3] = [230, 140, 40];
pub const AFTER_RGB: [u8; 3] = [60, 200, 90];
/// Colours of the per-pair series.
pub const ERROR_RGB: [u8; 3] = [235, 70, 70];
pub const FITNESS_RGB: [u8; 3] = [80, 170, 240];

/// What an alignment recording holds besides the clouds and the fitness.
#[derive(Clone, Copy, Debug)]
pub struct Contents {
    /// The true poses are known: translation errors and trajectories.
    pub truth: bool,
    /// Reference/query image pairs with their correspondences.
    pub images: bool,
}

/// The viewer layout of an alignment recording: the reference cloud and the query cloud before and
/// after alignment in one 3D view (reference vehicle frame; a second tab shows both routes in the
/// world frame when the truth is known) beside a reference/query image pair with its
/// correspondences, the per-pair translation error and the fitness. The timeline is `frame`
/// (query frame).
pub fn viewer_layout(reference: &str, query: &str, contents: Contents) -> Node {
    let base = format!("align/{reference}__{query}");
    let clouds = Node::view(
        "reference (blue), query before (orange) and after (green) alignment",
        Kind::Spatial3D,
        &base,
        &[
            "+ $origin/reference".to_owned(),
            "+ $origin/query_before".to_owned(),
            "+ $origin/query_after".to_owned(),
        ],
        Expect::Colour(REFERENCE_RGB, 0.002),
    );
    let mut left = vec![clouds];
    if contents.truth {
        left.push(Node::view(
            "routes (world frame, truth)",
            Kind::Spatial3D,
            "world",
            &[
                format!("+ {}", viz::trajectory_entity(reference)),
                format!("+ {}", viz::trajectory_entity(query)),
            ],
            Expect::Colour(REFERENCE_RGB, 0.0005),
        ));
    }
    let mut right = Vec::new();
    if contents.images {
        let image = |role: &str| {
            Node::view(
                &format!("{role} image and correspondences"),
                Kind::Spatial2D,
                &format!("{base}/correspondences/{role}"),
                &["+ $origin/**".to_owned()],
                Expect::Picture,
            )
        };
        right.push((
            1.2,
            Node::row(vec![(1.0, image("reference")), (1.0, image("query"))]),
        ));
    }
    if contents.truth {
        right.push((
            1.0,
            Node::view(
                "translation error per pair (m)",
                Kind::TimeSeries,
                &format!("{base}/translation_error_m"),
                &["+ $origin".to_owned()],
                Expect::Colour(ERROR_RGB, 0.0005),
            ),
        ));
    }
    right.push((
        1.0,
        Node::view(
            "fitness per pair",
            Kind::TimeSeries,
            &format!("{base}/fitness"),
            &["+ $origin".to_owned()],
            Expect::Colour(FITNESS_RGB, 0.0005),
        ),
    ));
    Node::row(vec![(1.3, Node::tabs(left)), (1.0, Node::column(right))])
}

pub struct AlignRecorder {
    rec: viz::PartialRecording,
    base: String,
    images_logged: usize,
}

fn err(e: impl std::fmt::Display) -> AlignError {
    AlignError::Input(format!("rerun: {e}"))
}

fn to_f32(points: &[Vector3<f64>]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect()
}

impl AlignRecorder {
    pub fn new(
        out: &Path,
        reference: &str,
        query: &str,
        contents: Contents,
    ) -> Result<AlignRecorder> {
        // One application id per sequence pair: the viewer keeps one layout per id, and each
        // pair's layout names its own entities.
        let look = viz::Look::new(
            &format!("align-{reference}__{query}"),
            &viewer_layout(reference, query, contents),
            viz::FRAME_TIMELINE,
        );
        let part = viz::PartialRecording::create(
            &out.join("recording.rrd"),
            &format!("align-{reference}-{query}"),
            look,
        )?;
        let base = format!("align/{reference}__{query}");
        for (name, rgb, label) in [
            ("translation_error_m", ERROR_RGB, "translation error (m)"),
            ("fitness", FITNESS_RGB, "fitness"),
        ] {
            viz::style_series(&part.rec, &format!("{base}/{name}"), rgb, label, false)?;
        }
        Ok(AlignRecorder {
            rec: part,
            base,
            images_logged: 0,
        })
    }

    /// Logs `pts` moved by `t` (as they are without it), downsampled, under `name` of the pair.
    fn log_cloud(
        &self,
        name: &str,
        pts: &[Vector3<f64>],
        t: Option<&Pose>,
        rgb: [u8; 3],
    ) -> Result<()> {
        let moved: Vec<Vector3<f64>> = match t {
            Some(t) => pts.iter().map(|p| (t * Point3::from(*p)).coords).collect(),
            None => pts.to_vec(),
        };
        self.rec
            .rec
            .log(
                format!("{}/{name}", self.base),
                &Points3D::new(to_f32(&voxel_downsample(&moved, 0.3)))
                    .with_colors([Rgba32::from_rgb(rgb[0], rgb[1], rgb[2])])
                    .with_radii([0.05f32]),
            )
            .map_err(err)
    }

    pub fn log_pair(
        &mut self,
        query_frame: usize,
        reference: &[Vector3<f64>],
        query: &[Vector3<f64>],
        guess: Option<Pose>,
        solution: Option<Pose>,
        decision: &str,
    ) -> Result<()> {
        viz::set_frame(&self.rec.rec, query_frame, 0.0);
        self.log_decision(decision)?;
        self.log_cloud("reference", reference, None, REFERENCE_RGB)?;
        self.log_cloud("query_before", query, guess.as_ref(), BEFORE_RGB)?;
        if solution.is_some() {
            self.log_cloud("query_after", query, solution.as_ref(), AFTER_RGB)
        } else {
            self.clear_after()
        }
    }

    /// Why the pair was accepted or refused (as `poses.csv`'s path and reason).
    fn log_decision(&mut self, decision: &str) -> Result<()> {
        self.rec
            .rec
            .log(
                format!("{}/decision", self.base),
                &re_sdk_types::archetypes::TextLog::new(decision.to_owned()),
            )
            .map_err(err)
    }

    /// No solution for this pair: the previous pair's aligned cloud must not linger.
    fn clear_after(&mut self) -> Result<()> {
        self.rec
            .rec
            .log(
                format!("{}/query_after", self.base),
                &re_sdk_types::archetypes::Clear::flat(),
            )
            .map_err(err)
    }

    /// A pair the sequence solution bridged: its query cloud at the bridged pose (replacing the
    /// pair's "no solution" in the viewer).
    pub fn log_bridged(
        &mut self,
        query_frame: usize,
        query: &[Vector3<f64>],
        pose: &Pose,
    ) -> Result<()> {
        viz::set_frame(&self.rec.rec, query_frame, 0.0);
        self.log_cloud("query_after", query, Some(pose), AFTER_RGB)
    }

    /// A pair refused after it was logged (its sigma above `[refine] max_sigma_m`): the new
    /// decision, and its aligned cloud cleared.
    pub fn log_refused(&mut self, query_frame: usize, decision: &str) -> Result<()> {
        viz::set_frame(&self.rec.rec, query_frame, 0.0);
        self.log_decision(decision)?;
        self.clear_after()
    }

    /// Per pair: fitness, and the vehicle-level translation error against the truth when known.
    pub fn log_series(&mut self, results: &[FrameResult], errors: &[Option<f64>]) -> Result<()> {
        for (r, e) in results.iter().zip(errors) {
            viz::set_frame(&self.rec.rec, r.query_frame, 0.0);
            self.rec
                .rec
                .log(
                    format!("{}/fitness", self.base),
                    &Scalars::new([r.solution.fitness]),
                )
                .map_err(err)?;
            if let Some(e) = e {
                self.rec
                    .rec
                    .log(
                        format!("{}/translation_error_m", self.base),
                        &Scalars::new([*e]),
                    )
                    .map_err(err)?;
            }
        }
        Ok(())
    }

    /// Trajectories (world frame) of both sequences.
    pub fn log_trajectories(
        &mut self,
        reference: &str,
        query: &str,
        ref_poses: &[Pose],
        query_poses: &[Pose],
    ) -> Result<()> {
        viz::log_trajectory_static(
            &self.rec.rec,
            &viz::trajectory_entity(reference),
            ref_poses,
            REFERENCE_RGB,
        )?;
        viz::log_trajectory_static(
            &self.rec.rec,
            &viz::trajectory_entity(query),
            query_poses,
            BEFORE_RGB,
        )?;
        Ok(())
    }

    pub fn log_correspondences(
        &mut self,
        ds: &Dataset,
        r: (&str, usize, &str),
        q: (&str, usize, &str),
        rows: &[[f32; 4]],
    ) -> Result<()> {
        if self.images_logged >= MAX_IMAGE_PAIRS || rows.is_empty() {
            return Ok(());
        }
        self.images_logged += 1;
        viz::set_frame(&self.rec.rec, q.1, 0.0);
        let step = (rows.len() / 100).max(1);
        let sample: Vec<&[f32; 4]> = rows.iter().step_by(step).collect();
        for (role, (seq, frame, cam), cols) in [("reference", r, [0, 1]), ("query", q, [2, 3])] {
            let e = format!("{}/correspondences/{role}", self.base);
            let png = std::fs::read(ds.layout.rgb(seq, cam, frame)).map_err(err)?;
            self.rec
                .rec
                .log(e.as_str(), &EncodedImage::from_file_contents(png))
                .map_err(err)?;
            // Rerun's pixel (0, 0) is a corner, relockit's a centre.
            let pts: Vec<[f32; 2]> = sample
                .iter()
                .map(|c| [c[cols[0]] + 0.5, c[cols[1]] + 0.5])
                .collect();
            self.rec
                .rec
                .log(
                    format!("{e}/points"),
                    &Points2D::new(pts).with_radii([1.5f32]),
                )
                .map_err(err)?;
        }
        Ok(())
    }

    pub fn finish(self) -> Result<()> {
        self.rec.finish()?;
        Ok(())
    }
}
