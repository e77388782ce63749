//! relockit's training stage: a Siamese U-Net producing feature pyramids for direct image alignment,
//! trained with the Gauss-Newton loss and the pixelwise contrastive loss of GN-Net
//! (von Stumberg et al., RA-L 2020).
//!
//! | file | question it answers |
//! | --- | --- |
//! | `config.rs` | what can be configured, and the defaults |
//! | `model.rs` | the U-Net |
//! | `loss.rs` | the contrastive and Gauss-Newton losses |
//! | `data.rs` | which pairs and matches a batch holds, read from an alignment's correspondences |
//! | `checkpoint.rs` | the run folder: checkpoints, resume, the best checkpoint |
//! | `feature_stats.rs` | a model's feature scale on training images, stored with each checkpoint (the tracker's thresholds) |
//! | `training.rs` | the optimisation loop, validation, progress |
//! | `pca.rs` | features to RGB for looking at them |
//! | `inference.rs` | a checkpoint applied to an image (`relockit features`) |
//! | `recording.rs` | the Rerun recording of a run |
//! | `torch_pt.rs` | the tensors of a `torch.save` state dict, without Python |
//! | `xfeat.rs` | the pretrained XFeat keypoint network of the learned indirect baseline |

pub mod bench;
pub mod checkpoint;
pub mod config;
mod cpu_backward;
mod cpu_forward;
pub mod data;
pub mod feature_stats;
pub mod inference;
pub mod loss;
pub mod model;
pub mod pca;
pub mod pose_loss;
pub mod recording;
pub mod torch_pt;
pub mod training;
pub mod xfeat;

pub use config::TrainConfig;

/// What can go wrong in training; every variant names the file or setting to fix.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{file}: {message}")]
    Config { file: String, message: String },
    #[error(transparent)]
    Core(#[from] relockit_core::Error),
    #[error("{0}")]
    Data(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("{0}")]
    Other(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// The compute device: Flex (pure-Rust CPU) by default, CUDA with the `cuda` feature and
/// `RELOCKIT_DEVICE=cuda` (or when named).
pub fn device(name: &str) -> Result<burn::tensor::Device> {
    match name {
        "cpu" | "flex" => Ok(burn::tensor::Device::flex()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(burn::tensor::Device::cuda(0)),
        other => Err(Error::Other(format!(
            "unknown device '{other}' (this build knows: cpu{})",
            if cfg!(feature = "cuda") {
                ", cuda"
            } else {
                "; build with --features cuda for cuda"
            }
        ))),
    }
}
