//! The presets of `reproduce`: which scene, training preset, steps and crop each one runs.

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow, bail};

/// What a preset runs.
pub struct Preset {
    pub name: &'static str,
    pub scene: &'static str,
    pub train_preset: &'static str,
    pub steps: usize,
    /// Training crop (0: whole images).
    pub crop: Option<u32>,
    /// Checkpoint (and score on the validation split) every this many steps (`None`: the
    /// training preset's).
    pub checkpoint_every: Option<usize>,
    /// Early stopping: stop a run once this many checkpoints in a row have not raised its
    /// validation tracking AUC (0: train all `steps`).
    pub patience: usize,
}

pub(super) fn preset(name: &str) -> Result<Preset> {
    Ok(match name {
        "smoke" => Preset {
            name: "smoke",
            scene: "smoke.toml",
            train_preset: "default",
            // Chosen by smoke's validation ablation (docs/RESULTS.md; `scripts/ablation.sh
            // runs/smoke`): at 300 steps GN-Net's validation AUC was still rising (0.281, below
            // gray's 0.391); at 1500 it is 0.760 / 0.879 (seeds 0 / 1), a run of a few minutes.
            steps: 1500,
            crop: None,
            checkpoint_every: None,
            patience: 0,
        },
        "medium" => Preset {
            name: "medium",
            scene: "medium.toml",
            train_preset: "default",
            // 5x the former 1000 steps at most; a checkpoint (and its validation tracking)
            // every 250 steps, and a run stops after 2000 steps without a better one. Patience 4
            // (1000 steps) stopped the first medium run at step 1750 of 5000: its validation AUC
            // swung by up to 0.33 between neighbouring checkpoints (docs/RESULTS.md).
            steps: 5000,
            crop: Some(128),
            checkpoint_every: Some(250),
            patience: 8,
        },
        "paper" => Preset {
            name: "paper",
            scene: "paper.toml",
            train_preset: "paper",
            steps: 0,
            crop: None,
            checkpoint_every: None,
            patience: 4,
        },
        other => bail!(
            "unknown preset {other:?}: use smoke, medium or paper, or give a scene file (.toml)"
        ),
    })
}

/// The preset and scene file of `reproduce`'s first argument: a preset name, or a scene file
/// (`.toml`), which gets the training of the preset nearest to its image width (smoke 128,
/// medium 256, paper 512 pixels; nearest on a log scale).
pub fn resolve(target: &str) -> Result<(Preset, PathBuf)> {
    let path = Path::new(target);
    if path.extension().is_some_and(|e| e == "toml") || path.is_file() {
        if !path.is_file() {
            bail!("scene file {target} not found");
        }
        // The loader's errors name the file already (most of them); the rest get its name here.
        let scene = relockit_gen::config::load_scene(path).map_err(|e| {
            let msg = e.to_string();
            if msg.contains(target) {
                anyhow!(msg)
            } else {
                anyhow!("scene file {target}: {msg}")
            }
        })?;
        let width = f64::from(scene.config.render.width.max(1));
        let nearest = [("smoke", 128.0), ("medium", 256.0), ("paper", 512.0)]
            .into_iter()
            .min_by(|a, b| {
                let d = |w: f64| (width / w).ln().abs();
                d(a.1).total_cmp(&d(b.1))
            })
            .map_or("smoke", |(n, _)| n);
        return Ok((preset(nearest)?, path.to_path_buf()));
    }
    let p = preset(target)?;
    let scene = scene_file(p.scene)?;
    Ok((p, scene))
}

/// The scene file of a preset: `scenes/NAME` under the working directory, else the repository's.
pub(super) fn scene_file(name: &str) -> Result<PathBuf> {
    let candidates = [
        PathBuf::from("scenes").join(name),
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("scenes")
            .join(name),
    ];
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| {
            anyhow!(
                "scene file scenes/{name} not found (looked in {} and {}): run from the repository root",
                candidates[0].display(),
                candidates[1].display()
            )
        })
}
