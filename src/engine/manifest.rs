//! The bundle manifest (docs/model-bundle.md) and the `ModelSpec` the rest of
//! the service reads sizes from. Unknown keys are ignored, as the contract
//! asks; every value the service depends on is checked here, once, at load.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::EngineError;

pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub name: String,
    pub version: String,
    pub dim: usize,
    pub floorplan: InputShape,
    pub image: InputShape,
    pub preprocess: PreprocessManifest,
    pub sequence: Option<SequenceManifest>,
    pub kappa: KappaManifest,
    pub heatmap: HeatmapManifest,
    pub stages: Stages,
    #[serde(default)]
    pub fixtures: Option<String>,
    #[serde(default)]
    pub evaluation: Option<serde_json::Value>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct InputShape {
    pub size: usize,
    pub patch: usize,
    pub grid: usize,
    pub tokens: usize,
    /// Width of this stage's tokens when it differs from the model `dim`:
    /// a floorplan stage may append per-cell features that the fusion
    /// reads (sloft-tiny 0.3: the marched wall distances). Absent = `dim`.
    #[serde(default)]
    pub dim: Option<usize>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct PreprocessManifest {
    pub color: String,
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub resize: String,
    pub keep_aspect: bool,
    pub placement: String,
    pub pad_value: f32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SequenceManifest {
    pub max_frames: usize,
    /// Summary tokens per frame, where the bundle has a `sequence_summaries`
    /// stage: a session keeps each frame's summaries, and the aggregator
    /// reads them beside the localized frame's tokens.
    #[serde(default)]
    pub summaries: Option<usize>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct KappaManifest {
    pub activation: String,
    pub scale: f64,
    pub offset: f64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct HeatmapManifest {
    pub size: usize,
    #[serde(default = "half")]
    pub cell_center: f64,
}

fn half() -> f64 {
    0.5
}

#[derive(Debug, Clone, Deserialize)]
pub struct Stages {
    pub floorplan_encoder: StageFile,
    pub image_encoder: StageFile,
    pub sequence_aggregator: Option<StageFile>,
    pub sequence_summaries: Option<StageFile>,
    pub fusion: StageFile,
}

#[derive(Debug, Clone, Deserialize)]
pub struct StageFile {
    pub file: String,
    pub sha256: String,
}

/// Normalisation applied after resizing: `(v / scale - mean[c]) / std[c]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalize {
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub pad_value: f32,
}

/// Everything the service needs to know about a model, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// `name@version`: names the model in answers and in cache keys.
    pub id: String,
    pub dim: usize,
    pub floorplan_size: usize,
    pub floorplan_tokens: usize,
    /// Width of a floorplan token (the cached floorplan is
    /// `floorplan_tokens x floorplan_dim`): `dim` unless the manifest says more.
    pub floorplan_dim: usize,
    pub image_size: usize,
    pub image_tokens: usize,
    pub heatmap_size: usize,
    pub cell_center: f64,
    pub normalize: Normalize,
    /// 0 when the bundle has no sequence aggregator.
    pub max_frames: usize,
    /// Summary tokens a session keeps per frame (the `sequence_summaries`
    /// stage's); 0: it keeps the frame's image tokens.
    pub sequence_summaries: usize,
    pub kappa_scale: f64,
    pub kappa_offset: f64,
}

impl ModelSpec {
    pub fn has_aggregator(&self) -> bool {
        self.max_frames > 0
    }

    /// Whether floorplan tokens of this shape are this model's (tokens
    /// persisted by another model are not).
    pub fn fits_floorplan(&self, rows: usize, dim: usize) -> bool {
        rows == self.floorplan_tokens && dim == self.floorplan_dim
    }

    /// Turns the raw (sigmoid) kappa head output into the concentration.
    pub fn concentration(&self, raw: f64) -> f64 {
        self.kappa_offset + self.kappa_scale * raw
    }
}

impl Manifest {
    pub fn load(dir: &Path) -> Result<Self, EngineError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| EngineError::Bundle { path: path.clone(), reason: format!("cannot read: {e}") })?;
        serde_json::from_str(&text)
            .map_err(|e| EngineError::Bundle { path, reason: format!("not a valid manifest: {e}") })
    }

    /// Checks the manifest against what this service implements.
    pub fn spec(&self, dir: &Path) -> Result<ModelSpec, EngineError> {
        let bad = |reason: String| EngineError::Bundle { path: dir.join("manifest.json"), reason };
        if self.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "format_version {} is not supported (this server reads {FORMAT_VERSION})",
                self.format_version
            )));
        }
        let p = &self.preprocess;
        let expect = |what: &str, got: &str, want: &str| {
            if got == want {
                Ok(())
            } else {
                Err(bad(format!("preprocess.{what} is {got:?}; only {want:?} is supported")))
            }
        };
        expect("color", &p.color, "rgb")?;
        expect("resize", &p.resize, "bilinear")?;
        expect("placement", &p.placement, "top_left")?;
        expect("kappa.activation", &self.kappa.activation, "sigmoid")?;
        if !p.keep_aspect {
            return Err(bad("preprocess.keep_aspect must be true".into()));
        }
        // written so that NaN fails too
        let positive = |v: f32| v > 0.0;
        if !positive(p.scale) || !p.std.iter().all(|s| positive(*s)) {
            return Err(bad("preprocess.scale and preprocess.std must be > 0".into()));
        }
        for (what, s) in [("floorplan", &self.floorplan), ("image", &self.image)] {
            if s.size == 0 || s.tokens == 0 {
                return Err(bad(format!("{what}.size and {what}.tokens must be > 0")));
            }
        }
        if self.dim == 0 || self.heatmap.size == 0 || self.heatmap.size > self.floorplan.size {
            return Err(bad("dim must be > 0 and 0 < heatmap.size <= floorplan.size".into()));
        }
        if self.image.dim.is_some_and(|d| d != self.dim) {
            return Err(bad("image.dim must equal dim (image tokens feed the aggregator and the fusion)".into()));
        }
        let floorplan_dim = self.floorplan.dim.unwrap_or(self.dim);
        if floorplan_dim < self.dim {
            return Err(bad(format!("floorplan.dim {floorplan_dim} is below dim {}", self.dim)));
        }
        let max_frames = match (&self.stages.sequence_aggregator, &self.sequence) {
            (None, _) => 0,
            (Some(_), Some(s)) if (1..=64).contains(&s.max_frames) => s.max_frames,
            (Some(_), _) => return Err(bad("sequence.max_frames must be 1..=64".into())),
        };
        let summaries = self.sequence.as_ref().and_then(|s| s.summaries);
        let sequence_summaries = match (&self.stages.sequence_summaries, summaries) {
            (None, None) => 0,
            (Some(_), Some(n)) if max_frames > 0 && (1..=self.image.tokens).contains(&n) => n,
            (Some(_), Some(_)) if max_frames == 0 => {
                return Err(bad("a sequence_summaries stage needs the sequence_aggregator it feeds".into()))
            }
            (Some(_), Some(n)) => {
                return Err(bad(format!("sequence.summaries {n} must be 1..={} (image.tokens)", self.image.tokens)))
            }
            (Some(_), None) => return Err(bad("a sequence_summaries stage needs sequence.summaries".into())),
            (None, Some(_)) => return Err(bad("sequence.summaries needs a sequence_summaries stage".into())),
        };
        Ok(ModelSpec {
            id: format!("{}@{}", self.name, self.version),
            dim: self.dim,
            floorplan_size: self.floorplan.size,
            floorplan_tokens: self.floorplan.tokens,
            floorplan_dim,
            image_size: self.image.size,
            image_tokens: self.image.tokens,
            heatmap_size: self.heatmap.size,
            cell_center: self.heatmap.cell_center,
            normalize: Normalize { scale: p.scale, mean: p.mean, std: p.std, pad_value: p.pad_value },
            max_frames,
            sequence_summaries,
            kappa_scale: self.kappa.scale,
            kappa_offset: self.kappa.offset,
        })
    }

    /// The stage files that exist in this bundle, with their expected hashes.
    pub fn stage_files(&self, dir: &Path) -> Vec<(&'static str, PathBuf, String)> {
        let s = &self.stages;
        let mut files = vec![
            ("floorplan_encoder", &s.floorplan_encoder),
            ("image_encoder", &s.image_encoder),
            ("fusion", &s.fusion),
        ];
        if let Some(agg) = &s.sequence_aggregator {
            files.push(("sequence_aggregator", agg));
        }
        if let Some(summaries) = &s.sequence_summaries {
            files.push(("sequence_summaries", summaries));
        }
        files.into_iter().map(|(n, f)| (n, dir.join(&f.file), f.sha256.to_lowercase())).collect()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) const EXAMPLE: &str = r#"{
      "format_version": 1, "name": "sloft-tiny", "version": "0.1.0", "config": "tiny",
      "dim": 96,
      "floorplan": {"size": 192, "patch": 4, "grid": 48, "tokens": 2304},
      "image": {"size": 128, "patch": 8, "grid": 16, "tokens": 256},
      "preprocess": {"color": "rgb", "scale": 255.0, "mean": [0.485, 0.456, 0.406],
        "std": [0.229, 0.224, 0.225], "resize": "bilinear", "keep_aspect": true,
        "placement": "top_left", "pad_value": 0.0},
      "sequence": {"max_frames": 7},
      "kappa": {"activation": "sigmoid", "scale": 64.0, "offset": 0.01},
      "heatmap": {"size": 192, "cell_center": 0.5},
      "stages": {
        "floorplan_encoder": {"file": "floorplan_encoder.onnx", "sha256": "AB"},
        "image_encoder": {"file": "image_encoder.onnx", "sha256": "ab"},
        "sequence_aggregator": {"file": "sequence_aggregator.onnx", "sha256": "ab"},
        "fusion": {"file": "fusion.onnx", "sha256": "ab"}},
      "evaluation": null,
      "something_new": {"readers": "ignore it"}
    }"#;

    #[test]
    fn example_manifest_gives_its_spec() {
        let m: Manifest = serde_json::from_str(EXAMPLE).unwrap();
        let spec = m.spec(Path::new("b")).unwrap();
        assert_eq!(spec.id, "sloft-tiny@0.1.0");
        assert_eq!((spec.floorplan_size, spec.floorplan_tokens), (192, 2304));
        assert_eq!((spec.image_size, spec.image_tokens, spec.dim), (128, 256, 96));
        assert_eq!(spec.max_frames, 7);
        assert!((spec.concentration(1.0) - 64.01).abs() < 1e-12);
        assert_eq!(m.stage_files(Path::new("b")).len(), 4);
        assert_eq!(m.stage_files(Path::new("b"))[0].2, "ab");
    }

    #[test]
    fn missing_aggregator_means_no_sequence_mode() {
        let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
        v["stages"].as_object_mut().unwrap().remove("sequence_aggregator");
        let m: Manifest = serde_json::from_value(v).unwrap();
        let spec = m.spec(Path::new("b")).unwrap();
        assert!(!spec.has_aggregator());
        assert_eq!(m.stage_files(Path::new("b")).len(), 3);
    }

    #[test]
    fn a_summaries_stage_comes_with_its_count_and_an_aggregator() {
        let spec = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
            edit(&mut v);
            let m: Manifest = serde_json::from_value(v).unwrap();
            m.spec(Path::new("b")).map(|s| (s.sequence_summaries, m.stage_files(Path::new("b")).len()))
        };
        assert_eq!(spec(&|_| {}).unwrap(), (0, 4), "absent: the session keeps the frames' tokens");
        let stage = serde_json::json!({"file": "sequence_summaries.onnx", "sha256": "ab"});
        let both = |v: &mut serde_json::Value| {
            v["stages"]["sequence_summaries"] = stage.clone();
            v["sequence"]["summaries"] = 4.into();
        };
        assert_eq!(spec(&both).unwrap(), (4, 5));
        let err = |edit: &dyn Fn(&mut serde_json::Value)| spec(edit).unwrap_err().to_string();
        assert!(err(&|v| v["stages"]["sequence_summaries"] = stage.clone()).contains("needs sequence.summaries"));
        assert!(err(&|v| v["sequence"]["summaries"] = 4.into()).contains("needs a sequence_summaries stage"));
        let too_many = err(&|v| {
            both(v);
            v["sequence"]["summaries"] = 300.into();
        });
        assert!(too_many.contains("sequence.summaries 300 must be 1..=256"), "{too_many}");
        let alone = err(&|v| {
            both(v);
            v["stages"].as_object_mut().unwrap().remove("sequence_aggregator");
        });
        assert!(alone.contains("needs the sequence_aggregator"), "{alone}");
    }

    #[test]
    fn floorplan_tokens_may_be_wider_than_dim() {
        let m: Manifest = serde_json::from_str(EXAMPLE).unwrap();
        assert_eq!(m.spec(Path::new("b")).unwrap().floorplan_dim, 96, "absent: dim");
        let with = |key: &str, dim: usize| {
            let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
            v[key]["dim"] = dim.into();
            serde_json::from_value::<Manifest>(v).unwrap().spec(Path::new("b"))
        };
        assert_eq!(with("floorplan", 168).unwrap().floorplan_dim, 168);
        let err = with("floorplan", 64).unwrap_err().to_string();
        assert!(err.contains("floorplan.dim 64"), "{err}");
        assert!(with("image", 168).unwrap_err().to_string().contains("image.dim"));
        assert_eq!(with("image", 96).unwrap().dim, 96);
    }

    #[test]
    fn unsupported_choices_are_refused_with_a_reason() {
        for (key, value) in [("placement", "center"), ("color", "bgr")] {
            let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
            v["preprocess"][key] = value.into();
            let m: Manifest = serde_json::from_value(v).unwrap();
            let err = m.spec(Path::new("b")).unwrap_err().to_string();
            assert!(err.contains(key), "{err}");
        }
        let mut v: serde_json::Value = serde_json::from_str(EXAMPLE).unwrap();
        v["format_version"] = 2.into();
        let m: Manifest = serde_json::from_value(v).unwrap();
        assert!(m.spec(Path::new("b")).is_err());
    }
}
