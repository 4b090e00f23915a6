//! The model side: bundle manifest, image decoding and preprocessing, the
//! inference stages behind a small synchronous trait, and postprocessing of
//! the heads into a pose. Nothing here knows about tokio or gRPC.

pub mod decode;
pub mod direct_conv;
pub mod direct_matmul;
pub mod direct_rows;
pub mod manifest;
pub mod postprocess;
pub mod preprocess;
pub mod resample;
pub mod stem;
pub mod tract;
pub mod turns;
pub mod vonmises;

use std::any::Any;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use tract_onnx::prelude::{IntoTValue, IntoTensor, TValue, Tensor};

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
///
/// The floats live in the engine's own tensor (`[1, rows, dim]`, shared, never
/// mutated): a stage's output becomes `Tokens` without a copy, and a later
/// stage reads cached tokens without one (a floorplan's are 864 KiB for the
/// tiny bundle, read by every frame).
#[derive(Clone)]
pub struct Tokens {
    pub rows: usize,
    pub dim: usize,
    value: TValue,
    /// What an engine prepared for these tokens once, shared by every clone
    /// (the tract engine: a fusion plan with a floorplan's tokens folded in,
    /// `tract::BakedFusion`). Empty until the engine fills it.
    prepared: Arc<OnceLock<Prepared>>,
}

/// An engine's preparation for one set of tokens and the bytes it holds.
#[derive(Clone)]
pub(crate) struct Prepared {
    pub(crate) value: Option<Arc<dyn Any + Send + Sync>>,
    pub(crate) bytes: usize,
}

impl Tokens {
    /// Tokens from their floats (copied once into the engine's aligned
    /// tensor). Panics when `data` is not `rows x dim` floats.
    pub fn new(rows: usize, dim: usize, data: Vec<f32>) -> Self {
        assert_eq!(rows * dim, data.len(), "tokens: {rows} x {dim} is not {} floats", data.len());
        let tensor = Tensor::from_shape(&[1, rows, dim], &data).expect("the shape was checked");
        Tokens { rows, dim, value: tensor.into_tvalue(), prepared: Arc::default() }
    }

    /// Tokens holding a stage's output as it is: plain f32, `rows x dim`
    /// values in all (any shape with that count; it is read as `[1, rows, dim]`).
    pub(crate) fn from_value(rows: usize, dim: usize, value: TValue) -> Result<Self, String> {
        let len = match value.as_plain_ram() {
            Some(view) => view.as_slice::<f32>().map_err(|e| format!("{e:#}"))?.len(),
            None => return Err("the tensor is not plain f32 in memory".into()),
        };
        if len != rows * dim {
            return Err(format!("{len} values, expected {rows} x {dim}"));
        }
        let value = if value.shape() == [1, rows, dim] {
            value
        } else {
            value.into_tensor().into_shape(&[1, rows, dim]).map_err(|e| format!("{e:#}"))?.into_tvalue()
        };
        Ok(Tokens { rows, dim, value, prepared: Arc::default() })
    }

    pub fn data(&self) -> &[f32] {
        // Both constructors check that the tensor is plain f32 of rows x dim values.
        self.value.as_plain_ram().and_then(|v| v.as_slice::<f32>().ok()).expect("tokens are plain f32")
    }

    /// The tensor `[1, rows, dim]`, shared (a stage input without a copy).
    pub(crate) fn value(&self) -> TValue {
        self.value.clone()
    }

    /// The floats, plus what an engine prepared for them (a floorplan's
    /// folded fusion plan), so a cache bounded in bytes counts both.
    pub fn bytes(&self) -> usize {
        self.rows * self.dim * std::mem::size_of::<f32>() + self.prepared.get().map_or(0, |p| p.bytes)
    }

    /// The engine's preparation for these tokens, made by `make` on the
    /// first call (from any clone) and shared from then on; `None` inside
    /// when it could not be made, and then not tried again.
    pub(crate) fn prepared(&self, make: impl FnOnce() -> Prepared) -> &Prepared {
        self.prepared.get_or_init(make)
    }
}

impl PartialEq for Tokens {
    fn eq(&self, other: &Self) -> bool {
        (self.rows, self.dim) == (other.rows, other.dim) && self.data() == other.data()
    }
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokens").field("rows", &self.rows).field("dim", &self.dim).finish_non_exhaustive()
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

/// `history`'s frames, then `current`: the frames an aggregator takes.
pub(crate) fn then<'a>(history: &[&'a Tokens], current: &'a Tokens) -> Vec<&'a Tokens> {
    history.iter().copied().chain([current]).collect()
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
    /// What a SEQUENCE stream keeps of a frame for the frames after it: its
    /// image tokens (the default), or what a bundle with a
    /// `sequence_summaries` stage makes of them (a few summary tokens).
    fn sequence_memory(&self, tokens: &Tokens) -> Result<Tokens, EngineError> {
        Ok(tokens.clone())
    }
    /// The frame being localized (`current`: its image tokens, and
    /// `memory`: its [`Engine::sequence_memory`]) aggregated with the
    /// memories of the frames before it (`history`, oldest first).
    fn aggregate_sequence(
        &self,
        history: &[&Tokens],
        current: &Tokens,
        _memory: &Tokens,
    ) -> Result<Tokens, EngineError> {
        self.aggregate(&then(history, current))
    }
    fn fuse(&self, pairs: &[(&Tokens, &Tokens)]) -> Result<Vec<FusionOutput>, EngineError>;
    /// Work done once per floorplan's tokens ahead of its frames, for tokens
    /// that did not come from `encode_floorplan` (read back from disk): the
    /// tract engine folds them into their own fusion plan. It may take a
    /// while (150-200 ms on the tiny bundle); call it off the async runtime.
    fn prepare_floorplan(&self, _tokens: &Tokens) {}
}

pub type SharedEngine = Arc<dyn Engine>;
