//! The model side: bundle manifest, image decoding and preprocessing, the
//! inference stages behind a small synchronous trait, and postprocessing of
//! the heads into a pose. Nothing here knows about tokio or gRPC.

pub mod decode;
pub mod manifest;
pub mod postprocess;
pub mod preprocess;
pub mod resample;
pub mod tract;
pub mod vonmises;

use std::path::PathBuf;
use std::sync::Arc;

pub use manifest::ModelSpec;
pub use preprocess::Preprocessed;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("model bundle {path}: {reason}")]
    Bundle { path: PathBuf, reason: String },
    #[error("stage {stage}: {reason}")]
    Stage { stage: &'static str, reason: String },
}

impl EngineError {
    pub fn stage(stage: &'static str, err: impl std::fmt::Display) -> Self {
        // tract errors carry their cause chain in the alternate form.
        EngineError::Stage { stage, reason: format!("{err:#}") }
    }
}

/// Encoder output: `rows` tokens of `dim` floats, row-major. Treated as
/// opaque outside the engine; cached for floorplans and held by sequence
/// sessions for frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Tokens {
    pub rows: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Tokens {
    pub fn new(rows: usize, dim: usize, data: Vec<f32>) -> Self {
        debug_assert_eq!(rows * dim, data.len());
        Tokens { rows, dim, data }
    }

    pub fn bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }
}

/// Heads of the fusion stage for one frame, as the model gives them.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionOutput {
    /// `size x size` logits, row-major, over the preprocessed floorplan.
    pub heatmap: Vec<f32>,
    pub heatmap_size: usize,
    /// `[cos, sin]` of the yaw in the floorplan frame.
    pub orientation: [f32; 2],
    /// Raw head output (0..1); see `ModelSpec::concentration`.
    pub kappa_raw: f32,
}

/// The inference stages of a bundle. Implementations are shared by every
/// worker thread, so `&self` methods must be safe to call concurrently.
/// Slices are batches: one output per input, in order.
pub trait Engine: Send + Sync + 'static {
    fn spec(&self) -> &ModelSpec;
    fn encode_floorplan(&self, plan: &Preprocessed) -> Result<Tokens, EngineError>;
    fn encode_images(&self, frames: &[&Preprocessed]) -> Result<Vec<Tokens>, EngineError>;
    /// `frames` oldest first; the last one is the frame being localized.
    fn aggregate(&self, frames: &[&Tokens]) -> Result<Tokens, EngineError>;
    fn fuse(&self, pairs: &[(&Tokens, &Tokens)]) -> Result<Vec<FusionOutput>, EngineError>;
}

pub type SharedEngine = Arc<dyn Engine>;
