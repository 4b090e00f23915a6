//! An engine with the bundle's shapes and trivial arithmetic, for tests of
//! transport, queueing and status codes where the model is not the point.
//! A gate can hold every frame inside the engine, to fill the queue
//! deterministically.

use std::sync::{Arc, Condvar, Mutex};

use floorloc::engine::manifest::Normalize;
use floorloc::engine::{Engine, EngineError, FusionOutput, ModelSpec, Preprocessed, Tokens};

pub struct FakeEngine {
    spec: ModelSpec,
    gate: Arc<Gate>,
    /// The CPUs the thread that last encoded a frame could run on.
    pub frame_cpus: Mutex<Option<floorloc::affinity::CpuList>>,
}

#[derive(Default)]
pub struct Gate {
    state: Mutex<GateState>,
    changed: Condvar,
}

#[derive(Default)]
struct GateState {
    closed: bool,
    inside: usize,
}

/// Opens the gate when dropped, so a failing test cannot leave a worker
/// blocked forever (which would hang the test binary).
pub struct Closed(Arc<Gate>);

impl Drop for Closed {
    fn drop(&mut self) {
        self.0.open();
    }
}

impl Gate {
    pub fn close(self: &Arc<Self>) -> Closed {
        self.state.lock().unwrap().closed = true;
        Closed(self.clone())
    }

    pub fn open(&self) {
        self.state.lock().unwrap().closed = false;
        self.changed.notify_all();
    }

    /// Frames currently held at the gate.
    pub fn inside(&self) -> usize {
        self.state.lock().unwrap().inside
    }

    /// Blocks (a test thread, not the runtime) until `n` frames wait.
    pub fn wait_inside(&self, n: usize) {
        let mut s = self.state.lock().unwrap();
        while s.inside < n {
            s = self.changed.wait(s).unwrap();
        }
    }

    fn pass(&self) {
        let mut s = self.state.lock().unwrap();
        s.inside += 1;
        self.changed.notify_all();
        while s.closed {
            s = self.changed.wait(s).unwrap();
        }
        s.inside -= 1;
    }
}

pub const SIZE: usize = 32;

impl FakeEngine {
    pub fn new() -> (Arc<Self>, Arc<Gate>) {
        let gate = Arc::new(Gate::default());
        let spec = ModelSpec {
            id: "fake@1".into(),
            dim: 4,
            floorplan_size: SIZE,
            floorplan_tokens: 16,
            floorplan_dim: 4,
            image_size: 16,
            image_tokens: 4,
            heatmap_size: SIZE,
            cell_center: 0.5,
            normalize: Normalize { scale: 255.0, mean: [0.5; 3], std: [0.5; 3], pad_value: 0.0 },
            max_frames: 7,
            sequence_summaries: 0,
            kappa_scale: 64.0,
            kappa_offset: 0.01,
        };
        (Arc::new(FakeEngine { spec, gate: gate.clone(), frame_cpus: Mutex::new(None) }), gate)
    }
}

impl Engine for FakeEngine {
    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn encode_floorplan(&self, plan: &Preprocessed) -> Result<Tokens, EngineError> {
        let mean = plan.data.iter().sum::<f32>() / plan.data.len() as f32;
        Ok(Tokens::new(16, 4, vec![mean; 64]))
    }

    fn encode_images(&self, frames: &[&Preprocessed]) -> Result<Vec<Tokens>, EngineError> {
        self.gate.pass();
        *self.frame_cpus.lock().unwrap() = floorloc::affinity::allowed().ok();
        Ok(frames
            .iter()
            .map(|f| Tokens::new(4, 4, vec![f.data.iter().sum::<f32>() / f.data.len() as f32; 16]))
            .collect())
    }

    fn aggregate(&self, frames: &[&Tokens]) -> Result<Tokens, EngineError> {
        // The number of frames, so tests can see what was aggregated.
        Ok(Tokens::new(4, 4, vec![frames.len() as f32; 16]))
    }

    fn fuse(&self, pairs: &[(&Tokens, &Tokens)]) -> Result<Vec<FusionOutput>, EngineError> {
        Ok(pairs
            .iter()
            .map(|(image, _)| {
                // Peak in row 3, at a column that tells the aggregate length.
                let col = (image.data()[0].abs() as usize).min(SIZE - 1);
                let mut heatmap = vec![0.0; SIZE * SIZE];
                heatmap[3 * SIZE + col] = 20.0;
                FusionOutput { heatmap, heatmap_size: SIZE, orientation: [0.0, 1.0], kappa_raw: 0.5 }
            })
            .collect())
    }
}
