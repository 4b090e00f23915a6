//! The bundle's stages in tract: each ONNX file is checked against its
//! manifest hash, typed with the manifest's shapes, optimised and made
//! runnable once at load. A `SimplePlan` runs through `&self`, so one plan
//! serves every worker thread.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use sha2::{Digest, Sha256};
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;

use super::direct_conv;
use super::manifest::Manifest;
use super::stem::{self, Stem};
use super::{Engine, EngineError, FusionOutput, ModelSpec, Prepared, Preprocessed, Tokens};

type Plan = Arc<TypedRunnableModel>;

/// A stage plan and where its named inputs and outputs sit.
struct Stage {
    name: &'static str,
    plan: Plan,
    outputs: Vec<usize>,
    /// Multiply-accumulates of one run (tract's cost model of the typed
    /// graph; None where a dim is symbolic).
    macs: Option<u64>,
    /// Where the plan's matrix products run (TractEngine::with_intra_op_threads).
    threads: Threads,
}

/// Where a stage's matrix products run.
#[derive(Clone, Default)]
enum Threads {
    /// On the calling thread.
    #[default]
    Caller,
    /// On `pool` (shared by every worker) when no other stage of the engine
    /// is running, else on the calling thread: a lone frame gets the cores,
    /// a busy server runs each frame on its own worker's thread. `running`
    /// counts the engine's stage runs in progress; a stage too small to gain
    /// from the pool (`pool` None) still counts, so the others know the cores
    /// are taken. Decode and post-processing are not counted, so they can
    /// overlap a pooled stage for a moment (three threads on two cores).
    WhenIdle { pool: Option<Executor>, running: Arc<AtomicUsize> },
}

/// A stage run in progress, counted while it lives.
struct Running<'a>(&'a AtomicUsize);

impl Drop for Running<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Threads {
    /// The executor for a run starting now, and its count in `running`.
    fn enter(&self) -> (Executor, Option<Running<'_>>) {
        match self {
            Threads::Caller => (Executor::SingleThread, None),
            Threads::WhenIdle { pool, running } => {
                let others = running.fetch_add(1, Ordering::AcqRel);
                let executor = match pool {
                    Some(pool) if others == 0 => pool.clone(),
                    _ => Executor::SingleThread,
                };
                (executor, Some(Running(running)))
            }
        }
    }
}

/// A stage of at least this many multiply-accumulates a run uses the
/// intra-op pool; a smaller one pays more to hand its products out than
/// the second core saves. Measured on 2 cores (docs/performance.md,
/// sixteenth round): the tiny image encoder (85 M) and floorplan encoder
/// (440 M) ran faster on two threads, the tiny fusion stage (30 M) slower.
const POOL_MIN_MACS: u64 = 50_000_000;

impl Stage {
    fn new(name: &'static str, plan: Plan, outputs: Vec<usize>, macs: Option<u64>) -> Self {
        Stage { name, plan, outputs, macs, threads: Threads::Caller }
    }

    /// Whether the intra-op pool pays for this stage: large enough, or of
    /// unknown size (a symbolic dim: the paper-size aggregator).
    fn wants_pool(&self) -> bool {
        self.macs.is_none_or(|m| m >= POOL_MIN_MACS)
    }

    fn run(&self, inputs: TVec<TValue>) -> Result<Vec<TValue>, EngineError> {
        let (executor, running) = self.threads.enter();
        let out = multithread_tract_scope(executor, || self.plan.run(inputs));
        drop(running);
        clear_upper_vector_state();
        let out = out.map_err(|e| EngineError::stage(self.name, e))?;
        Ok(self.outputs.iter().map(|i| out[*i].clone()).collect())
    }
}

/// A stage as `TractEngine::pool_stages` reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolStage {
    pub name: &'static str,
    /// Multiply-accumulates of one run; None where a dim is symbolic.
    pub macs: Option<u64>,
    /// Runs on the intra-op pool when no other stage runs.
    pub pooled: bool,
}

/// Multiply-accumulates of one run of a typed graph, by tract's cost model;
/// None if a count is symbolic (a node whose cost tract cannot tell counts
/// as none).
fn macs(model: &TypedModel) -> Option<u64> {
    let mut total = 0u64;
    for node in model.nodes() {
        let Ok(facts) = model.node_input_facts(node.id) else { continue };
        let Ok(costs) = node.op.cost(&facts) else { continue };
        for (cost, count) in costs {
            if matches!(cost, tract_onnx::tract_core::ops::Cost::FMA(_)) {
                total = total.saturating_add(u64::try_from(count.to_i64().ok()?).unwrap_or(0));
            }
        }
    }
    Some(total)
}

/// tract's AVX-512 kernels can return with the upper halves of the vector
/// registers dirty. Until a `vzeroupper`, every legacy-SSE instruction on
/// that thread pays a false-dependency penalty (on Intel since Skylake-SP),
/// and the code after a stage is mostly SSE (libm's `expf`, image decode,
/// post-processing): measured, the post-processing of one tiny-model
/// heatmap went from about 1 ms to 9 ms on a worker thread. Clearing the
/// state after each stage restores the plain speed.
#[inline]
fn clear_upper_vector_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn zeroupper() {
            std::arch::x86_64::_mm256_zeroupper();
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: AVX is present (checked at run time).
            unsafe { zeroupper() }
        }
    }
}

pub struct TractEngine {
    spec: ModelSpec,
    floorplan: Stage,
    image: Stage,
    /// The encoders' first convolutions as matrix products over patches the
    /// engine gathers (stem.rs); None where a file's stem is another shape.
    floorplan_stem: Option<Stem>,
    image_stem: Option<Stem>,
    aggregator: Option<Aggregator>,
    fusion: Stage,
    /// The fusion stage typed (before optimisation), to fold a floorplan's
    /// tokens into; None when folding is off (`with_folded_floorplans`).
    fusion_typed: Option<Arc<TypedModel>>,
    /// Size of the fusion file: the weights a folded plan holds its own
    /// packed copy of (an estimate of its bytes with the tokens').
    fusion_bytes: usize,
    /// Which engine folded a floorplan's plan (tokens outlive engines in tests).
    id: u64,
}

/// A floorplan gets its own folded fusion plan only while the fusion file is
/// at most this large. Each folded plan holds its own packed copy of the
/// weights: the tiny bundle's (2 MB) costs ~2.8 MiB a floorplan and saves
/// 20-32 % of every frame's fusion stage; the paper size's (112 MB) ran no
/// faster (65-72 ms a frame against 65-71 for the shared plan) and counted
/// 116 MB a floorplan against the cache (docs/performance.md, sixteenth round).
const FOLD_MAX_FUSION_BYTES: usize = 16 << 20;

/// Whether folding floorplans into their own fusion plans pays for a fusion
/// file of this size.
fn folding_pays(fusion_bytes: usize) -> bool {
    fusion_bytes <= FOLD_MAX_FUSION_BYTES
}

/// A fusion plan with one floorplan's tokens folded in as constants: tract
/// computes what depends on the plan alone once, when it optimises, and
/// packs the tokens for its matrix products once, instead of on every frame
/// (on the tiny bundle 36 % of the fusion stage was packing operands, most of
/// them the floorplan's). It takes the image tokens only.
pub(crate) struct BakedFusion {
    engine: u64,
    stage: Stage,
}

impl TractEngine {
    fn aggregator(&self) -> Result<&Aggregator, EngineError> {
        self.aggregator.as_ref().ok_or(EngineError::Stage {
            stage: "sequence_aggregator",
            reason: "this bundle has no sequence aggregator".into(),
        })
    }

    /// The floorplan stage alone: its tokens, without the folded fusion plan
    /// that `encode_floorplan` also builds (what the engine benchmark times
    /// against onnxruntime's run of the same file).
    pub fn run_floorplan_stage(&self, plan: &Preprocessed) -> Result<Tokens, EngineError> {
        let input = encoder_input(self.floorplan.name, self.floorplan_stem, self.spec.floorplan_size, &plan.data)?;
        let out = self.floorplan.run(tvec![input])?;
        let (k, c) = (self.spec.floorplan_tokens, self.spec.floorplan_dim);
        tokens(self.floorplan.name, "floorplan_tokens", k, c, out)
    }

    pub fn load(dir: &Path) -> Result<Self, EngineError> {
        let manifest = Manifest::load(dir)?;
        let spec = manifest.spec(dir)?;
        for (_, path, sha) in manifest.stage_files(dir) {
            verify_sha256(&path, &sha)?;
        }
        let file = |stage: &super::manifest::StageFile| dir.join(&stage.file);
        let (c, sf, si) = (spec.dim, spec.floorplan_size, spec.image_size);
        let (kf, ki, cf) = (spec.floorplan_tokens, spec.image_tokens, spec.floorplan_dim);
        let stages = &manifest.stages;
        let (floorplan, floorplan_stem) =
            load_encoder("floorplan_encoder", &file(&stages.floorplan_encoder), "floorplan", sf, "floorplan_tokens")?;
        let (image, image_stem) =
            load_encoder("image_encoder", &file(&stages.image_encoder), "image", si, "image_tokens")?;
        let fusion_path = file(&stages.fusion);
        let fusion_inputs = [("image_tokens", vec![1, ki, c]), ("floorplan_tokens", vec![1, kf, cf])];
        let parsed = load_model("fusion", &fusion_path)?;
        let fusion = build_stage("fusion", parsed.clone(), &dims(&fusion_inputs), FUSION_OUTPUTS)?;
        let fusion_bytes = std::fs::metadata(&fusion_path).map_or(0, |m| m.len() as usize);
        let fusion_typed = if folding_pays(fusion_bytes) {
            Some(Arc::new(typed_stage("fusion", parsed, &dims(&fusion_inputs))?))
        } else {
            None
        };
        let summaries = stages.sequence_summaries.as_ref().map(|f| (file(f), spec.sequence_summaries));
        let aggregator = match &stages.sequence_aggregator {
            None => None,
            Some(f) => Some(Aggregator::load(&file(f), summaries.as_ref(), spec.max_frames, ki, c)?),
        };
        static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        let id = NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Ok(TractEngine {
            spec,
            floorplan,
            image,
            floorplan_stem,
            image_stem,
            aggregator,
            fusion,
            fusion_typed,
            fusion_bytes,
            id,
        })
    }

    /// Whether each floorplan gets its own fusion plan with its tokens folded
    /// in (on by default where the fusion file is small enough to pay,
    /// `FOLD_MAX_FUSION_BYTES`): frames then skip the plan-only work and the
    /// packing of the plan's tokens, at about 50-200 ms more per
    /// PutFloorplan and the plan's own copy of the fusion weights per cached
    /// floorplan. Off: one fusion plan for every floorplan.
    pub fn with_folded_floorplans(mut self, on: bool) -> Self {
        if !on {
            self.fusion_typed = None;
        }
        self
    }

    /// The folded fusion plan of a floorplan's tokens, made on first use
    /// (PutFloorplan makes it with the tokens) and kept with them. None when
    /// folding is off or failed (then the shared plan serves; logged once).
    fn folded<'t>(&self, plan: &'t Tokens) -> Option<&'t Stage> {
        let typed = self.fusion_typed.as_ref()?;
        let prepared = plan.prepared(|| match self.fold(typed, plan) {
            Ok(stage) => Prepared {
                value: Some(Arc::new(BakedFusion { engine: self.id, stage })),
                bytes: self.fusion_bytes + plan.rows * plan.dim * std::mem::size_of::<f32>(),
            },
            Err(e) => {
                tracing::warn!(error = %e, "folding a floorplan into the fusion plan failed; the shared plan serves it");
                Prepared { value: None, bytes: 0 }
            }
        });
        let baked = prepared.value.as_ref()?.downcast_ref::<BakedFusion>()?;
        (baked.engine == self.id).then_some(&baked.stage)
    }

    fn fold(&self, typed: &TypedModel, plan: &Tokens) -> Result<Stage, EngineError> {
        let name = self.fusion.name;
        let err = |e| EngineError::stage(name, e);
        expect_shape(name, "floorplan_tokens", plan, self.spec.floorplan_tokens, self.spec.floorplan_dim)?;
        let mut model = typed.clone();
        let outlet = model.input_outlets().map_err(err)?[1];
        let mut patch = TypedModelPatch::default();
        let konst = patch.add_const("folded_floorplan_tokens", plan.value().into_arc_tensor()).map_err(err)?;
        patch.shunt_outside(&model, outlet, konst).map_err(err)?;
        patch.apply(&mut model).map_err(err)?;
        let image = model.input_outlets().map_err(err)?[0];
        model.set_input_outlets(&[image]).map_err(err)?;
        let outputs = positions_typed(name, &model, FUSION_OUTPUTS)?;
        let plan = direct_conv::optimized(model).map_err(err)?.into_runnable().map_err(err)?;
        // the shared fusion stage's size and threads: the fold removes work, it adds none
        let mut stage = Stage::new(name, plan, outputs, self.fusion.macs);
        stage.threads = self.fusion.threads.clone();
        Ok(stage)
    }

    /// Gives the stages a pool of `threads` threads for their matrix
    /// products, shared by every caller (1: none, the default). A stage runs
    /// on it only when no other stage of this engine is running and it is
    /// large enough to gain (`POOL_MIN_MACS`); otherwise on the calling
    /// thread. So a lone stream gets the cores, and a loaded server keeps one
    /// frame per core instead of making its workers compete for the same ones.
    pub fn with_intra_op_threads(mut self, threads: usize) -> Self {
        let pool = (threads > 1).then(|| Executor::multithread_with_name(threads, "floorloc-mm"));
        let running = Arc::new(AtomicUsize::new(0));
        let aggregator = self.aggregator.iter_mut().flat_map(|a| a.stages_mut());
        for stage in [&mut self.floorplan, &mut self.image, &mut self.fusion].into_iter().chain(aggregator) {
            stage.threads = match &pool {
                None => Threads::Caller,
                Some(pool) => {
                    Threads::WhenIdle { pool: stage.wants_pool().then(|| pool.clone()), running: running.clone() }
                }
            };
        }
        self
    }

    /// Whether registered floorplans get their own folded fusion plans.
    pub fn folds_floorplans(&self) -> bool {
        self.fusion_typed.is_some()
    }

    /// Each stage's size and whether it runs on the intra-op pool when idle
    /// (for the log, the benchmark and the tests).
    pub fn pool_stages(&self) -> Vec<PoolStage> {
        let aggregator = self.aggregator.iter().flat_map(|a| a.stages());
        [&self.floorplan, &self.image, &self.fusion]
            .into_iter()
            .chain(aggregator)
            .map(|s| PoolStage {
                name: s.name,
                macs: s.macs,
                pooled: matches!(&s.threads, Threads::WhenIdle { pool: Some(_), .. }),
            })
            .collect()
    }

    /// The names of the stages that run on the intra-op pool when idle.
    pub fn pooled_stage_names(&self) -> Vec<&'static str> {
        self.pool_stages().into_iter().filter(|s| s.pooled).map(|s| s.name).collect()
    }
}

fn verify_sha256(path: &Path, expected: &str) -> Result<(), EngineError> {
    let bad = |reason: String| EngineError::Bundle { path: path.to_owned(), reason };
    let mut file = std::fs::File::open(path).map_err(|e| bad(format!("cannot open: {e}")))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf).map_err(|e| bad(format!("cannot read: {e}")))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    let got = hex::encode(hasher.finalize());
    if got != expected {
        return Err(bad(format!("sha256 is {got}, the manifest says {expected}")));
    }
    Ok(())
}

fn load_model(name: &'static str, path: &Path) -> Result<InferenceModel, EngineError> {
    // The exporter's shape hints name the batch symbolically; the shapes set
    // here (concrete where the service knows them) are the ones that count.
    onnx_loader().model_for_path(path).map_err(|e| EngineError::stage(name, e))
}

/// The ONNX loader as the engine configures it: the exporter's value info and
/// output shapes ignored (the shapes the engine sets are the ones that count).
pub fn onnx_loader() -> tract_onnx::Onnx {
    tract_onnx::onnx().with_ignore_value_info(true).with_ignore_output_shapes(true)
}

/// The model's inputs reordered to the order this code feeds them, typed
/// with `inputs`' shapes.
fn order_and_type_inputs(
    name: &'static str,
    model: &mut InferenceModel,
    inputs: &[(&str, TVec<TDim>)],
) -> Result<(), EngineError> {
    let err = |e| EngineError::stage(name, e);
    let input_outlets = model.input_outlets().map_err(err)?.to_vec();
    let names: Vec<&str> = inputs.iter().map(|(n, _)| *n).collect();
    let at = positions(name, model, &input_outlets, &names)?;
    if input_outlets.len() != inputs.len() {
        return Err(EngineError::Stage { stage: name, reason: format!("expects {} inputs", input_outlets.len()) });
    }
    let order: Vec<OutletId> = at.iter().map(|i| input_outlets[*i]).collect();
    model.set_input_outlets(&order).map_err(err)?;
    for (slot, (_, shape)) in inputs.iter().enumerate() {
        model.set_input_fact(slot, f32::fact(shape.clone()).into()).map_err(err)?;
    }
    Ok(())
}

/// Positions of the named model inputs (outputs), so a file whose
/// inputs come in another order still works.
fn positions(
    name: &'static str,
    model: &InferenceModel,
    outlets: &[OutletId],
    wanted: &[&str],
) -> Result<Vec<usize>, EngineError> {
    let labels: Vec<String> =
        outlets.iter().map(|o| model.outlet_label(*o).unwrap_or(&model.node(o.node).name).to_string()).collect();
    named(name, &labels, wanted)
}

/// Where each wanted name sits among `labels`.
fn named(name: &'static str, labels: &[String], wanted: &[&str]) -> Result<Vec<usize>, EngineError> {
    wanted
        .iter()
        .map(|w| {
            labels.iter().position(|l| l == w).ok_or_else(|| EngineError::Stage {
                stage: name,
                reason: format!("has no tensor named {w:?} (it has {labels:?})"),
            })
        })
        .collect()
}

const FUSION_OUTPUTS: &[&str] = &["heatmap", "orientation", "kappa"];

fn dims<'a>(inputs: &[(&'a str, Vec<usize>)]) -> Vec<(&'a str, TVec<TDim>)> {
    inputs.iter().map(|(n, s)| (*n, s.iter().map(|d| d.to_dim()).collect())).collect()
}

/// A parsed stage with its inputs in `inputs`' order and typed with their
/// shapes, not yet optimised.
fn typed_stage(
    name: &'static str,
    mut model: InferenceModel,
    inputs: &[(&str, TVec<TDim>)],
) -> Result<TypedModel, EngineError> {
    let err = |e| EngineError::stage(name, e);
    order_and_type_inputs(name, &mut model, inputs)?;
    model.into_typed().map_err(err)
}

/// Output positions of a typed model by name.
fn positions_typed(name: &'static str, model: &TypedModel, wanted: &[&str]) -> Result<Vec<usize>, EngineError> {
    let labels: Vec<String> = model
        .output_outlets()
        .map_err(|e| EngineError::stage(name, e))?
        .iter()
        .map(|o| model.outlet_label(*o).unwrap_or(&model.node(o.node).name).to_string())
        .collect();
    named(name, &labels, wanted)
}

/// An encoder stage whose first convolution, where it is the 3x3 stride-2
/// stem of the CNN encoders, is rewritten to take the image's patches
/// (stem.rs); the Stem says so. Other files load as they are.
fn load_encoder(
    name: &'static str,
    path: &Path,
    input: &str,
    side: usize,
    output: &str,
) -> Result<(Stage, Option<Stem>), EngineError> {
    let (model, stem) =
        stem::parse(&onnx_loader(), path, Some(input), side).map_err(|e| EngineError::stage(name, e))?;
    let shape = stem.map_or_else(|| vec![1, 3, side, side], |s| s.shape().to_vec());
    Ok((build_stage(name, model, &dims(&[(input, shape)]), &[output])?, stem))
}

/// An encoder's input tensor: the image, or its patches where the stem was rewritten.
fn encoder_input(name: &'static str, stem: Option<Stem>, side: usize, image: &[f32]) -> Result<TValue, EngineError> {
    match stem {
        Some(stem) => Ok(stem.tensor(image).map_err(|e| EngineError::stage(name, e))?.into()),
        None => tensor(name, &[1, 3, side, side], image),
    }
}

/// A parsed stage typed with `inputs`' shapes (symbolic where a dim is),
/// optimised with the engine's direct kernels (the 3x3 convolutions and the
/// products with small constant weights, where the CPU serves them:
/// direct_conv.rs, direct_matmul.rs) and made runnable.
fn build_stage(
    name: &'static str,
    mut model: InferenceModel,
    inputs: &[(&str, TVec<TDim>)],
    outputs: &[&str],
) -> Result<Stage, EngineError> {
    let err = |e| EngineError::stage(name, e);
    order_and_type_inputs(name, &mut model, inputs)?;
    let output_outlets = model.output_outlets().map_err(err)?.to_vec();
    let outputs = positions(name, &model, &output_outlets, outputs)?;
    let typed = model.into_typed().map_err(err)?;
    let count = macs(&typed);
    let plan = direct_conv::optimized(typed).map_err(err)?.into_runnable().map_err(err)?;
    Ok(Stage::new(name, plan, outputs, count))
}

/// One plan per frame count while the plans' copies of the aggregator file
/// (its size times the frame counts) stay under this.
const PER_COUNT_PLANS_MAX_BYTES: u64 = 64 << 20;

/// The aggregator takes 1..=max_frames frames. A small one gets one plan per
/// frame count, each optimised for its concrete shape: one plan with a
/// symbolic count ran the tiny aggregator over 7 frames in 7.1 ms, the plan
/// for 7 in 4.6 (tract packs and tiles its matrix products only where it
/// knows the sizes). Those plans hold their own copies of the weights, so a
/// large aggregator (the paper size: 38.6 MB, +175 MiB for seven plans and
/// no faster, its matrix products being large anyway) keeps one symbolic plan.
///
/// With a `sequence_summaries` stage (bundle 0.12.0 on) a session keeps each
/// frame's few summary tokens, made once when the frame comes, and the plan
/// for m frames reads the localized frame's tokens and m frames' summaries:
/// it no longer reads (or the session holds) six earlier frames' tokens.
struct Aggregator {
    plans: AggregatorPlans,
    max_frames: usize,
    /// The summaries stage and the summaries it makes of a frame.
    summarizer: Option<(Stage, usize)>,
}

enum AggregatorPlans {
    /// plan i aggregates i + 1 frames
    PerCount(Vec<Stage>),
    Symbolic(Stage),
}

impl Aggregator {
    fn load(
        path: &Path,
        summaries: Option<&(PathBuf, usize)>,
        max_frames: usize,
        ki: usize,
        c: usize,
    ) -> Result<Self, EngineError> {
        Self::load_with(path, summaries, max_frames, ki, c, PER_COUNT_PLANS_MAX_BYTES)
    }

    fn load_with(
        path: &Path,
        summaries: Option<&(PathBuf, usize)>,
        max_frames: usize,
        ki: usize,
        c: usize,
        per_count_max: u64,
    ) -> Result<Self, EngineError> {
        let name = "sequence_aggregator";
        let model = load_model(name, path)?;
        let size = std::fs::metadata(path).map_err(|e| EngineError::stage(name, e))?.len();
        let frame = || tvec![1.to_dim(), ki.to_dim(), c.to_dim()];
        let build = |model, frames: TDim| match summaries {
            None => {
                let shape = tvec![1.to_dim(), frames, ki.to_dim(), c.to_dim()];
                build_stage(name, model, &[("frame_tokens", shape)], &["image_tokens"])
            }
            Some((_, s)) => {
                let summaries = tvec![1.to_dim(), frames, s.to_dim(), c.to_dim()];
                build_stage(name, model, &[("frame_tokens", frame()), ("summaries", summaries)], &["image_tokens"])
            }
        };
        let summarizer = match summaries {
            None => None,
            Some((path, s)) => {
                let name = "sequence_summaries";
                let stage = build_stage(name, load_model(name, path)?, &[("frame_tokens", frame())], &["summaries"])?;
                Some((stage, *s))
            }
        };
        let plans = if size.saturating_mul(max_frames as u64) <= per_count_max {
            AggregatorPlans::PerCount(
                (1..=max_frames).map(|m| build(model.clone(), m.to_dim())).collect::<Result<_, _>>()?,
            )
        } else {
            let frames = model.symbols.sym("M");
            AggregatorPlans::Symbolic(build(model, frames.into())?)
        };
        Ok(Aggregator { plans, max_frames, summarizer })
    }

    fn plan(&self, frames: usize) -> Result<&Stage, EngineError> {
        if !(1..=self.max_frames).contains(&frames) {
            return Err(EngineError::Stage {
                stage: "sequence_aggregator",
                reason: format!("takes 1 to {} frames, got {frames}", self.max_frames),
            });
        }
        Ok(match &self.plans {
            AggregatorPlans::PerCount(plans) => &plans[frames - 1],
            AggregatorPlans::Symbolic(plan) => plan,
        })
    }

    fn stages(&self) -> impl Iterator<Item = &Stage> {
        let plans = match &self.plans {
            AggregatorPlans::PerCount(plans) => plans.as_slice(),
            AggregatorPlans::Symbolic(plan) => std::slice::from_ref(plan),
        };
        plans.iter().chain(self.summarizer.iter().map(|(s, _)| s))
    }

    fn stages_mut(&mut self) -> impl Iterator<Item = &mut Stage> {
        let plans = match &mut self.plans {
            AggregatorPlans::PerCount(plans) => plans.as_mut_slice(),
            AggregatorPlans::Symbolic(plan) => std::slice::from_mut(plan),
        };
        plans.iter_mut().chain(self.summarizer.iter_mut().map(|(s, _)| s))
    }
}

fn tensor(name: &'static str, shape: &[usize], data: &[f32]) -> Result<TValue, EngineError> {
    Ok(Tensor::from_shape(shape, data).map_err(|e| EngineError::stage(name, e))?.into())
}

fn floats(name: &'static str, value: &TValue) -> Result<Vec<f32>, EngineError> {
    let view = value.try_as_plain_ram().map_err(|e| EngineError::stage(name, e))?;
    Ok(view.as_slice::<f32>().map_err(|e| EngineError::stage(name, e))?.to_vec())
}

/// The stage's first output as tokens (no copy: the tokens hold the tensor).
fn tokens(name: &'static str, what: &str, rows: usize, dim: usize, out: Vec<TValue>) -> Result<Tokens, EngineError> {
    let value = out.into_iter().next().ok_or_else(|| EngineError::stage(name, format!("{what}: no output")))?;
    Tokens::from_value(rows, dim, value).map_err(|reason| EngineError::stage(name, format!("{what}: {reason}")))
}

/// Frames' [1, rows, dim] tensors side by side, as one [1, frames, rows, dim].
fn side_by_side(name: &'static str, held: &[TValue]) -> Result<TValue, EngineError> {
    let mut t = Tensor::stack_tensors(0, held).map_err(|e| EngineError::stage(name, e))?;
    t.insert_axis(0).map_err(|e| EngineError::stage(name, e))?;
    Ok(t.into())
}

/// Tokens go into a stage as they are held ([1, rows, dim]), so their
/// shape, not only their count, must be the stage's.
fn expect_shape(name: &'static str, what: &str, t: &Tokens, rows: usize, dim: usize) -> Result<(), EngineError> {
    if (t.rows, t.dim) == (rows, dim) {
        Ok(())
    } else {
        Err(EngineError::Stage {
            stage: name,
            reason: format!("{what} are {} x {}, expected {rows} x {dim}", t.rows, t.dim),
        })
    }
}

fn expect_len(name: &'static str, what: &str, got: usize, want: usize) -> Result<(), EngineError> {
    if got == want {
        Ok(())
    } else {
        Err(EngineError::Stage { stage: name, reason: format!("{what} has {got} values, expected {want}") })
    }
}

impl Engine for TractEngine {
    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn encode_floorplan(&self, plan: &Preprocessed) -> Result<Tokens, EngineError> {
        let tokens = self.run_floorplan_stage(plan)?;
        // the folded fusion plan now, so its cost lands on PutFloorplan, not on a first frame
        self.folded(&tokens);
        Ok(tokens)
    }

    fn encode_images(&self, frames: &[&Preprocessed]) -> Result<Vec<Tokens>, EngineError> {
        let (k, c) = (self.spec.image_tokens, self.spec.dim);
        frames
            .iter()
            .map(|frame| {
                let input = encoder_input(self.image.name, self.image_stem, self.spec.image_size, &frame.data)?;
                tokens(self.image.name, "image_tokens", k, c, self.image.run(tvec![input])?)
            })
            .collect()
    }

    fn aggregate(&self, frames: &[&Tokens]) -> Result<Tokens, EngineError> {
        let agg = self.aggregator()?;
        if agg.summarizer.is_some() {
            agg.plan(frames.len())?; // the count's error before any work
                                     // every frame's summaries first, as a session makes them one frame at a time
            let memories = frames.iter().map(|f| self.sequence_memory(f)).collect::<Result<Vec<_>, _>>()?;
            let ((current, _), (memory, history)) = frames
                .split_last()
                .zip(memories.split_last())
                .ok_or(EngineError::Stage { stage: "sequence_aggregator", reason: "no frames".into() })?;
            return self.aggregate_sequence(&history.iter().collect::<Vec<_>>(), current, memory);
        }
        let stage = agg.plan(frames.len())?;
        let (k, c) = (self.spec.image_tokens, self.spec.dim);
        let mut held = Vec::with_capacity(frames.len());
        for f in frames {
            expect_shape(stage.name, "a frame's image_tokens", f, k, c)?;
            held.push(f.value());
        }
        // the frames' [1, k, c] tensors side by side: [1, frames, k, c] (one copy)
        let input = side_by_side(stage.name, &held)?;
        tokens(stage.name, "image_tokens", k, c, stage.run(tvec![input])?)
    }

    fn sequence_memory(&self, frame: &Tokens) -> Result<Tokens, EngineError> {
        let Some((stage, s)) = self.aggregator.as_ref().and_then(|a| a.summarizer.as_ref()) else {
            return Ok(frame.clone());
        };
        let (k, c) = (self.spec.image_tokens, self.spec.dim);
        expect_shape(stage.name, "image_tokens", frame, k, c)?;
        tokens(stage.name, "summaries", *s, c, stage.run(tvec![frame.value()])?)
    }

    fn aggregate_sequence(
        &self,
        history: &[&Tokens],
        current: &Tokens,
        memory: &Tokens,
    ) -> Result<Tokens, EngineError> {
        let agg = self.aggregator()?;
        let Some((_, s)) = &agg.summarizer else {
            return self.aggregate(&super::then(history, current));
        };
        let stage = agg.plan(history.len() + 1)?;
        let (k, c) = (self.spec.image_tokens, self.spec.dim);
        expect_shape(stage.name, "the frame's image_tokens", current, k, c)?;
        let mut held = Vec::with_capacity(history.len() + 1);
        for m in history.iter().copied().chain([memory]) {
            expect_shape(stage.name, "a frame's summaries", m, *s, c)?;
            held.push(m.value());
        }
        // [1, frames, s, c] (a copy of a few rows a frame)
        let summaries = side_by_side(stage.name, &held)?;
        tokens(stage.name, "image_tokens", k, c, stage.run(tvec![current.value(), summaries])?)
    }

    fn prepare_floorplan(&self, tokens: &Tokens) {
        self.folded(tokens);
    }

    fn fuse(&self, pairs: &[(&Tokens, &Tokens)]) -> Result<Vec<FusionOutput>, EngineError> {
        let name = self.fusion.name;
        let (ki, kf, c) = (self.spec.image_tokens, self.spec.floorplan_tokens, self.spec.dim);
        let cf = self.spec.floorplan_dim;
        let h = self.spec.heatmap_size;
        pairs
            .iter()
            .map(|(image, plan)| {
                // the cached tokens go in as they are held (`Tokens::value`), not copied
                expect_shape(name, "image_tokens", image, ki, c)?;
                expect_shape(name, "floorplan_tokens", plan, kf, cf)?;
                let out = match self.folded(plan) {
                    Some(stage) => stage.run(tvec![image.value()])?,
                    None => self.fusion.run(tvec![image.value(), plan.value()])?,
                };
                let heatmap = floats(name, &out[0])?;
                expect_len(name, "heatmap", heatmap.len(), h * h)?;
                let orientation = floats(name, &out[1])?;
                expect_len(name, "orientation", orientation.len(), 2)?;
                let kappa = floats(name, &out[2])?;
                expect_len(name, "kappa", kappa.len(), 1)?;
                Ok(FusionOutput {
                    heatmap,
                    heatmap_size: h,
                    orientation: [orientation[0], orientation[1]],
                    kappa_raw: kappa[0],
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(agg: &Aggregator, frames: usize, ki: usize, c: usize) -> Vec<f32> {
        let data = |n: usize| -> Vec<f32> { (0..n).map(|i| ((i * 7919) % 2003) as f32 / 1001.5 - 1.0).collect() };
        let inputs = match &agg.summarizer {
            None => tvec![tensor("sequence_aggregator", &[1, frames, ki, c], &data(frames * ki * c)).unwrap()],
            Some((_, s)) => tvec![
                tensor("sequence_aggregator", &[1, ki, c], &data(ki * c)).unwrap(),
                tensor("sequence_aggregator", &[1, frames, *s, c], &data(frames * s * c)).unwrap(),
            ],
        };
        floats("sequence_aggregator", &agg.plan(frames).unwrap().run(inputs).unwrap()[0]).unwrap()
    }

    /// The shipped bundle's aggregator file and its summaries stage, if any.
    fn shipped_aggregator(dir: &Path, spec: &ModelSpec) -> (PathBuf, Option<(PathBuf, usize)>) {
        let summaries =
            (spec.sequence_summaries > 0).then(|| (dir.join("sequence_summaries.onnx"), spec.sequence_summaries));
        (dir.join("sequence_aggregator.onnx"), summaries)
    }

    /// The per-count plans of a small aggregator and the one symbolic plan
    /// kept for a large one compute the same tokens, for every frame count.
    #[test]
    fn per_count_plans_equal_the_symbolic_plan() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny");
        let spec = Manifest::load(&dir).unwrap().spec(&dir).unwrap();
        let (path, summaries) = shipped_aggregator(&dir, &spec);
        let (m, ki, c) = (spec.max_frames, spec.image_tokens, spec.dim);
        let per_count = Aggregator::load_with(&path, summaries.as_ref(), m, ki, c, u64::MAX).unwrap();
        let symbolic = Aggregator::load_with(&path, summaries.as_ref(), m, ki, c, 0).unwrap();
        assert!(matches!(&per_count.plans, AggregatorPlans::PerCount(p) if p.len() == m));
        assert!(matches!(symbolic.plans, AggregatorPlans::Symbolic(_)));
        for frames in [1, 2, m] {
            let (a, b) = (run(&per_count, frames, ki, c), run(&symbolic, frames, ki, c));
            let d = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert!(d < 1e-4, "{frames} frames: max abs diff {d}");
        }
        assert!(symbolic.plan(m + 1).is_err() && per_count.plan(0).is_err());
    }

    /// The pool goes to the stages large enough to gain from it (by tract's
    /// count of their multiply-accumulates), and to none without threads.
    #[test]
    fn the_pool_serves_the_large_stages() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny");
        let engine = TractEngine::load(&dir).unwrap();
        let image = engine.pool_stages().into_iter().find(|s| s.name == "image_encoder").unwrap();
        // the tiny image encoder: 0.17 GFLOP (scripts/onnx_flops.py), 85 M multiply-accumulates
        let m = image.macs.unwrap();
        assert!((70_000_000..100_000_000).contains(&m), "image encoder: {m} multiply-accumulates");
        assert!(engine.pooled_stage_names().is_empty());
        let pooled: Vec<(&str, bool)> =
            engine.with_intra_op_threads(2).pool_stages().into_iter().map(|s| (s.name, s.pooled)).collect();
        for (name, on) in &pooled {
            let want = matches!(*name, "floorplan_encoder" | "image_encoder");
            assert_eq!(*on, want, "{name}: {pooled:?}");
        }
        // a run that fails (an input of the wrong shape) leaves the count of runs as it was
        let engine = TractEngine::load(&dir).unwrap().with_intra_op_threads(2);
        let bad = tensor("image_encoder", &[1, 3, 8, 8], &[0.0; 192]).unwrap();
        assert!(engine.image.run(tvec![bad]).is_err());
        let Threads::WhenIdle { running, .. } = &engine.image.threads else { panic!("no pool") };
        assert_eq!(running.load(Ordering::Acquire), 0);
        // a stage of unknown size (a symbolic frame count) gets the pool
        let spec = Manifest::load(&dir).unwrap().spec(&dir).unwrap();
        let (path, summaries) = shipped_aggregator(&dir, &spec);
        let symbolic =
            Aggregator::load_with(&path, summaries.as_ref(), spec.max_frames, spec.image_tokens, spec.dim, 0).unwrap();
        let first = symbolic.stages().next().unwrap();
        assert!(first.macs.is_none() && first.wants_pool());
    }

    /// The tiny bundle's floorplans are folded into their own fusion plans,
    /// a paper-size fusion file's are not.
    #[test]
    fn folding_is_kept_for_small_fusion_files() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny");
        let engine = TractEngine::load(&dir).unwrap();
        assert!(engine.folds_floorplans() && engine.fusion_bytes < 4 << 20);
        assert!(!engine.with_folded_floorplans(false).folds_floorplans());
        // the paper-size export's fusion.onnx: 111.7 MB
        assert!(!folding_pays(111_700_000) && folding_pays(2_000_000));
    }

    /// A stage run counts as running while it lasts; only a run that starts
    /// alone gets the pool.
    #[test]
    fn only_a_lone_run_gets_the_pool() {
        let running = Arc::new(AtomicUsize::new(0));
        let pool = Executor::multithread(2);
        let big = Threads::WhenIdle { pool: Some(pool), running: running.clone() };
        let small = Threads::WhenIdle { pool: None, running: running.clone() };
        let is_pool = |e: &Executor| !matches!(e, Executor::SingleThread);
        {
            let (e, _r) = big.enter();
            assert!(is_pool(&e));
            assert_eq!(running.load(Ordering::Acquire), 1);
            let (e2, _r2) = big.enter();
            assert!(!is_pool(&e2), "a second run at the same time stays on its caller");
        }
        assert_eq!(running.load(Ordering::Acquire), 0);
        let (e, _r) = small.enter();
        assert!(!is_pool(&e));
        let (e2, _r2) = big.enter();
        assert!(!is_pool(&e2), "a small stage running takes a core too");
        assert!(matches!(Threads::Caller.enter(), (Executor::SingleThread, None)));
    }
}
