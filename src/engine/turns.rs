//! Test-time plan rotation (`floorloc serve --plan-turns N`): every frame is
//! localized against the floorplan turned by N quarter turns (0 and 180
//! degrees for 2, all four for 4) and the heatmaps, brought back to the
//! plan's own pixels, are combined; the heading stays the unturned plan's.
//! The whole square input turns (its padding with it), so the plan's
//! letterbox geometry is not needed.
//!
//! Measured on the tiny bundle's test floors (`python -m
//! floorloc_trainer.evaluate --config tiny-light-aggregator --checkpoint
//! ../models/sloft-tiny/weights.pt --plan-turns 4`, which computes the
//! same): README, "Test-time rotation". It costs N
//! fusion stages a frame and N floorplan encodes a PutFloorplan, and a
//! cached floorplan counts the turns' tokens twice (the concatenation that
//! is persisted, and each turn's own) plus each turn's folded fusion plan:
//! about 5x a plain floorplan's bytes with 4 turns, 2.5x with 2 (tiny
//! bundle: 18.4 and 9.2 MB against 3.7).
//!
//! `PlanTurns` wraps any engine: the floorplan's tokens it hands out are the
//! turns' tokens one after another (what the store persists, and what
//! `fits_floorplan` checks against `N x` the bundle's rows), with the turns
//! themselves, as the inner engine's own tokens, kept in their preparation.

use std::any::Any;
use std::sync::Arc;

use super::{Engine, EngineError, FusionOutput, ModelSpec, Prepared, Preprocessed, SharedEngine, Tokens};

/// The quarter turns of N turns: 2 = half a turn apart, 4 = every quarter.
pub fn turns_of(count: usize) -> Option<&'static [usize]> {
    match count {
        1 => Some(&[0]),
        2 => Some(&[0, 2]),
        4 => Some(&[0, 1, 2, 3]),
        _ => None,
    }
}

pub struct PlanTurns {
    inner: SharedEngine,
    turns: &'static [usize],
    spec: ModelSpec,
}

/// The inner engine's tokens of each turn, in `turns` order.
struct Parts(Vec<Tokens>);

impl PlanTurns {
    /// `inner` answering against `count` turns of every floorplan (2 or 4).
    /// Its spec's id gains `+turnsN` (answers say which mode made them, and
    /// tokens persisted in another mode are not read back) and its floorplan
    /// rows are N times the bundle's.
    pub fn new(inner: SharedEngine, count: usize) -> Result<Self, String> {
        let turns = turns_of(count)
            .filter(|t| t.len() > 1)
            .ok_or_else(|| format!("--plan-turns: {count} is not 2 or 4 (1 needs no wrapper)"))?;
        let mut spec = inner.spec().clone();
        if spec.heatmap_size != spec.floorplan_size {
            return Err(format!(
                "--plan-turns: the heatmap ({}) must cover the floorplan input ({}) cell for pixel",
                spec.heatmap_size, spec.floorplan_size
            ));
        }
        spec.id = format!("{}+turns{count}", spec.id);
        spec.floorplan_tokens *= turns.len();
        Ok(PlanTurns { inner, turns, spec })
    }

    /// The turns' tokens of a floorplan's combined tokens: made on the first
    /// call for tokens read back from the store (split, each prepared by the
    /// inner engine), kept from `encode_floorplan` otherwise.
    fn parts<'a>(&self, tokens: &'a Tokens) -> Result<&'a [Tokens], EngineError> {
        let n = self.turns.len();
        let prepared = tokens.prepared(|| {
            if tokens.rows == 0 || tokens.dim == 0 || tokens.rows % n != 0 {
                return Prepared { value: None, bytes: 0 };
            }
            let rows = tokens.rows / n;
            let parts: Vec<Tokens> = tokens
                .data()
                .chunks_exact(rows * tokens.dim)
                .map(|chunk| {
                    let part = Tokens::new(rows, tokens.dim, chunk.to_vec());
                    self.inner.prepare_floorplan(&part);
                    part
                })
                .collect();
            parts_prepared(parts)
        });
        prepared.value.as_ref().and_then(|v| v.downcast_ref::<Parts>()).map(|p| p.0.as_slice()).ok_or_else(|| {
            EngineError::Stage {
                stage: "fusion",
                reason: format!("floorplan tokens of {} rows are not {n} turns of this model's", tokens.rows),
            }
        })
    }
}

fn parts_prepared(parts: Vec<Tokens>) -> Prepared {
    let bytes = parts.iter().map(Tokens::bytes).sum();
    Prepared { value: Some(Arc::new(Parts(parts)) as Arc<dyn Any + Send + Sync>), bytes }
}

/// For a `size x size` plane turned by `k` quarter turns counter-clockwise
/// as displayed (numpy's `rot90(x, k)` over the last two axes), calls
/// `f(to, from)` for every output cell with the input cell it comes from:
/// output (i, j) is input (j, size-1-i) for one turn. Row-major indices.
fn for_each_turned(size: usize, k: usize, mut f: impl FnMut(usize, usize)) {
    let (n, last) = (size as isize, size as isize - 1);
    // input index of output (i, j) = start + i * down + j * across
    let (start, down, across) = match k % 4 {
        0 => (0, n, 1),
        1 => (last, -1, n),
        2 => (last * n + last, -n, -1),
        _ => (last * n, 1, -n),
    };
    for i in 0..n {
        for j in 0..n {
            f((i * n + j) as usize, (start + i * down + j * across) as usize);
        }
    }
}

/// `channels` square `size x size` planes, row-major, turned by `k` quarter
/// turns (`for_each_turned`).
pub fn turn_planes(data: &[f32], channels: usize, size: usize, k: usize) -> Vec<f32> {
    assert_eq!(data.len(), channels * size * size, "turn_planes: not {channels} planes of {size}x{size}");
    let mut out = vec![0.0; data.len()];
    for (plane_in, plane_out) in data.chunks_exact(size * size).zip(out.chunks_exact_mut(size * size)) {
        for_each_turned(size, k, |to, from| plane_out[to] = plane_in[from]);
    }
    out
}

impl Engine for PlanTurns {
    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn encode_floorplan(&self, plan: &Preprocessed) -> Result<Tokens, EngineError> {
        if plan.size != self.spec.floorplan_size || plan.data.len() != 3 * plan.size * plan.size {
            return Err(EngineError::Stage {
                stage: "floorplan_encoder",
                reason: format!("a {} px floorplan input, expected {} px", plan.size, self.spec.floorplan_size),
            });
        }
        let mut parts = Vec::with_capacity(self.turns.len());
        for &k in self.turns {
            let part = if k == 0 {
                self.inner.encode_floorplan(plan)?
            } else {
                let data = turn_planes(&plan.data, 3, plan.size, k);
                self.inner.encode_floorplan(&Preprocessed { size: plan.size, data, geometry: plan.geometry })?
            };
            // what the inner engine prepares ahead of frames, before the bytes are summed
            self.inner.prepare_floorplan(&part);
            parts.push(part);
        }
        let (rows, dim) = (parts[0].rows, parts[0].dim);
        let mut all = Vec::with_capacity(parts.len() * rows * dim);
        for part in &parts {
            all.extend_from_slice(part.data());
        }
        let tokens = Tokens::new(parts.len() * rows, dim, all);
        tokens.prepared(|| parts_prepared(parts));
        Ok(tokens)
    }

    fn encode_images(&self, frames: &[&Preprocessed]) -> Result<Vec<Tokens>, EngineError> {
        self.inner.encode_images(frames)
    }

    fn aggregate(&self, frames: &[&Tokens]) -> Result<Tokens, EngineError> {
        self.inner.aggregate(frames)
    }

    fn sequence_memory(&self, tokens: &Tokens) -> Result<Tokens, EngineError> {
        self.inner.sequence_memory(tokens)
    }

    fn aggregate_sequence(
        &self,
        history: &[&Tokens],
        current: &Tokens,
        memory: &Tokens,
    ) -> Result<Tokens, EngineError> {
        self.inner.aggregate_sequence(history, current, memory)
    }

    fn prepare_floorplan(&self, tokens: &Tokens) {
        // tokens of another shape fail on their first frame, with the reason
        let _ = self.parts(tokens);
    }

    /// The inner engine's answers for every (frame, turn), combined per
    /// frame: the heatmap logits turned back and averaged (the normalised
    /// geometric mean of the turns' distributions once post-processing
    /// takes their softmax: each turn's own normaliser is a constant shift);
    /// the heading and its concentration are the plan's as given (the first
    /// turn's): combining the turns' headings measured worse.
    fn fuse(&self, pairs: &[(&Tokens, &Tokens)]) -> Result<Vec<FusionOutput>, EngineError> {
        let n = self.turns.len();
        let mut inner_pairs = Vec::with_capacity(pairs.len() * n);
        for (image, plan) in pairs {
            for part in self.parts(plan)? {
                inner_pairs.push((*image, part));
            }
        }
        let outs = self.inner.fuse(&inner_pairs)?;
        outs.chunks_exact(n)
            .map(|turned| {
                let size = turned[0].heatmap_size;
                if turned.iter().any(|out| out.heatmap_size != size || out.heatmap.len() != size * size) {
                    return Err(EngineError::Stage { stage: "fusion", reason: "heatmaps of unequal sizes".into() });
                }
                let mut heatmap = vec![0.0f32; size * size];
                let w = 1.0 / n as f32;
                for (out, &k) in turned.iter().zip(self.turns) {
                    // each turn's map turned back into the plan's own cells, added in place
                    for_each_turned(size, 4 - k, |to, from| heatmap[to] += out.heatmap[from] * w);
                }
                let first = &turned[0];
                Ok(FusionOutput {
                    heatmap,
                    heatmap_size: size,
                    orientation: first.orientation,
                    kappa_raw: first.kappa_raw,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests;
