//! A split's image pairs and their correspondence files, checked against the alignment that wrote
//! them, and the readers of their matches and images.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use relockit_core::dataset::Dataset;

use crate::config::DataConfig;
use crate::{Error, Result};
pub use relockit_core::outputs::alignment::PairKind;

/// One image pair and its correspondence file.
#[derive(Clone, Debug)]
pub struct PairEntry {
    pub kind: PairKind,
    /// `(sequence, frame, camera)` of image a (the reference) and b (the query).
    pub a: (String, usize, String),
    pub b: (String, usize, String),
    /// `.npy` of `(u_a, v_a, u_b, v_b)` rows, level-0 pixels.
    pub file: PathBuf,
    pub count: usize,
}

/// The usable pairs of one split.
#[derive(Clone, Debug)]
pub struct PairSet {
    pub split: String,
    pub entries: Vec<PairEntry>,
    pub inter: Vec<usize>,
    pub intra: Vec<usize>,
}

/// Reads every `correspondences/index.csv` under `alignment_dir` and keeps the pairs whose two
/// sequences belong to `split`.
pub fn load_split(
    ds: &Dataset,
    alignment_dir: &Path,
    split: &str,
    cfg: &DataConfig,
) -> Result<PairSet> {
    let seqs: BTreeSet<&String> = ds
        .manifest
        .splits
        .get(split)
        .ok_or_else(|| {
            Error::Data(format!(
                "the benchmark {} has no split '{split}' (it has: {})",
                ds.layout.root.display(),
                ds.manifest
                    .splits
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?
        .iter()
        .collect();
    check_alignment_complete(ds, alignment_dir, &seqs)?;
    let mut entries = Vec::new();
    let dirs = std::fs::read_dir(alignment_dir).map_err(|e| {
        Error::Data(format!(
            "cannot read the alignment folder {}: {e} (run `relockit align-sequences` first)",
            alignment_dir.display()
        ))
    })?;
    let mut dirs: Vec<PathBuf> = dirs.filter_map(|d| d.ok().map(|d| d.path())).collect();
    dirs.sort();
    for dir in dirs {
        if !relockit_core::outputs::alignment::index_path(&dir).is_file() {
            continue;
        }
        for row in relockit_core::outputs::alignment::read_index(&dir)? {
            let (a, b) = (row.reference(), row.query());
            if !seqs.contains(&a.0) || !seqs.contains(&b.0) || row.count < cfg.min_matches {
                continue;
            }
            if row.kind == PairKind::Intra && a.1.abs_diff(b.1) > cfg.max_intra_offset {
                continue;
            }
            entries.push(PairEntry {
                kind: row.kind,
                file: row.path_in(&dir)?,
                a,
                b,
                count: row.count,
            });
        }
    }
    if entries.is_empty() {
        return Err(Error::Data(format!(
            "split '{split}' has no pairs with at least {} correspondences under {} \
             (run `relockit align-sequences --all` for this benchmark, or lower data.min_matches)",
            cfg.min_matches,
            alignment_dir.display()
        )));
    }
    let inter = (0..entries.len())
        .filter(|&i| entries[i].kind == PairKind::Inter)
        .collect();
    let intra = (0..entries.len())
        .filter(|&i| entries[i].kind == PairKind::Intra)
        .collect();
    Ok(PairSet {
        split: split.to_string(),
        entries,
        inter,
        intra,
    })
}

/// Refuses an alignment that lacks a sequence pair of the split's sequences `seqs` (every
/// sequence of the reference weather with each other drive of its route) or holds one that is
/// incomplete (`relockit_core::outputs::alignment::verify`): training on part of the labels
/// without a word would change the experiment.
fn check_alignment_complete(
    ds: &Dataset,
    alignment_dir: &Path,
    seqs: &BTreeSet<&String>,
) -> Result<()> {
    let m = &ds.manifest;
    let mut problems = Vec::new();
    for r in m
        .sequences
        .iter()
        .filter(|s| s.weather == m.reference_weather && seqs.contains(&s.name))
    {
        for q in m
            .sequences
            .iter()
            .filter(|q| q.route == r.route && q.name != r.name && seqs.contains(&q.name))
        {
            let dir = alignment_dir.join(format!("{}__{}", r.name, q.name));
            if !dir.is_dir() {
                problems.push(format!("{} is missing", dir.display()));
            } else if let Err(e) = relockit_core::outputs::alignment::verify(&dir) {
                problems.push(format!("{} is incomplete: {e}", dir.display()));
            }
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    Err(Error::Data(format!(
        "the alignment {} is incomplete ({} sequence pairs): {}; run `relockit align-sequences --all` for the benchmark again",
        alignment_dir.display(),
        problems.len(),
        problems.join("; ")
    )))
}

/// Reads and checks a correspondence file against the image size.
pub fn read_matches(path: &Path, width: u32, height: u32) -> Result<Vec<[f32; 4]>> {
    let rows = relockit_core::npy::read_npy_f32::<4>(path)?;
    let (w, h) = (width as f32 - 0.5, height as f32 - 0.5);
    for (i, r) in rows.iter().enumerate() {
        let inside = |u: f32, v: f32| {
            u.is_finite() && v.is_finite() && u >= -0.5 && v >= -0.5 && u <= w && v <= h
        };
        if !inside(r[0], r[1]) || !inside(r[2], r[3]) {
            return Err(Error::Data(format!(
                "{} row {i}: correspondence ({}, {}) -> ({}, {}) lies outside the {width}x{height} images",
                path.display(),
                r[0],
                r[1],
                r[2],
                r[3]
            )));
        }
    }
    if rows.is_empty() {
        return Err(Error::Data(format!(
            "{}: no correspondences",
            path.display()
        )));
    }
    Ok(rows)
}

/// An image as `[C, H, W]` values in [0, 1] (RGB, or gray when `channels == 1`).
pub fn read_image(
    ds: &Dataset,
    id: &(String, usize, String),
    channels: usize,
) -> Result<(Vec<f32>, u32, u32)> {
    let rgb = ds.rgb(&id.0, &id.2, id.1)?;
    let (w, h) = rgb.dimensions();
    Ok((image_to_chw(&rgb, channels), w, h))
}

/// `[C, H, W]` in [0, 1] from an 8-bit RGB image.
pub fn image_to_chw(rgb: &image::RgbImage, channels: usize) -> Vec<f32> {
    let (w, h) = rgb.dimensions();
    let n = (w * h) as usize;
    let mut out = vec![0.0f32; channels * n];
    for (i, p) in rgb.pixels().enumerate() {
        if channels == 1 {
            out[i] = (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
                / 255.0;
        } else {
            for c in 0..3 {
                out[c * n + i] = f32::from(p[c]) / 255.0;
            }
        }
    }
    out
}
