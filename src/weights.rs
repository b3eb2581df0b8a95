//! TIM-GCN weights in safetensors, with the reference PyTorch `state_dict` names and shapes,
//! so a checkpoint saved by the authors' code loads as is and ours loads into theirs.
//!
//! Loading infers and validates the [`ModelConfig`] (from `__metadata__` where present, from
//! the tensor shapes otherwise) and checks every tensor: present, float32, the right shape,
//! finite. Any problem is a [`WeightError`] naming the tensor, never a panic.
//!
//! The names, shapes and order of the tensors are defined once, by the parameter tree in
//! [`tree`]; this file only reads and writes it. [`fold`] turns it into the eval-mode model the
//! inference backends run.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::config::{ConfigError, ModelConfig, TimBank, PAPER_BANKS};
use crate::data::audit::RecordingRef;
use crate::data::skeleton::{Skeleton, H36M, SKELETONS};

pub mod fold;
pub mod tree;

pub use fold::{Affine, Folded, FoldedLayer};
pub use tree::{
    batchnorm_layers, tensor_specs, BatchNorm, ConvBank, GcBlock, GraphConv, ModelWeights, Prefix, TensorKind, TensorSpec,
    NUM_BATCHES_TRACKED,
};

#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    #[error("cannot read weight file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("not a valid safetensors file: {0}")]
    Format(String),
    #[error("tensor `{0}` is missing")]
    Missing(String),
    #[error("tensor `{name}` has dtype {found}, expected F32")]
    Dtype { name: String, found: String },
    #[error("tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape { name: String, found: Vec<usize>, expected: Vec<usize> },
    #[error("tensor `{name}` holds a non-finite value (NaN or infinity) at index {index}")]
    NonFinite { name: String, index: usize },
    #[error("unexpected tensor `{0}`: not part of a TIM-GCN state_dict")]
    Unexpected(String),
    #[error("inconsistent weights: {0}")]
    Structure(String),
    #[error("metadata `{key}` = {value:?} is not valid: {why}")]
    Metadata { key: String, value: String, why: String },
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// `__metadata__` key of a file of seeded random weights (`posecast random-weights`): the seed.
pub const RANDOM_SEED_KEY: &str = "random_seed";

impl ModelWeights {
    /// The seed of seeded random weights (`posecast random-weights`), `None` for any other file.
    pub fn random_seed(&self) -> Option<&str> {
        self.metadata.get(RANDOM_SEED_KEY).map(String::as_str)
    }

    /// The recordings the weights were trained on (`__metadata__["train_recordings"]`, written
    /// by `posecast train`); `None` for files that do not say.
    pub fn train_recordings(&self) -> Result<Option<Vec<RecordingRef>>, WeightError> {
        let key = "train_recordings";
        self.metadata
            .get(key)
            .map(|v| serde_json::from_str(v).map_err(|e| WeightError::Metadata { key: key.into(), value: v.clone(), why: e.to_string() }))
            .transpose()
    }
}

/// Every tensor name and shape a model of this config has, in the canonical order (excluding
/// `num_batches_tracked`, which carries no weights): [`tensor_specs`] without the kinds.
pub fn expected_tensors(c: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    tensor_specs(c).into_iter().map(|s| (s.name, s.shape)).collect()
}

fn meta_usize(meta: &BTreeMap<String, String>, key: &str) -> Result<Option<usize>, WeightError> {
    match meta.get(key) {
        None => Ok(None),
        Some(v) => {
            v.trim().parse::<usize>().map(Some).map_err(|e| WeightError::Metadata { key: key.into(), value: v.clone(), why: e.to_string() })
        }
    }
}

/// What a file holds under one of the tree's names, before the config (and so the expected
/// shape) is known.
struct Found {
    name: String,
    shape: Option<Vec<usize>>,
}

impl Found {
    fn shape(&self) -> Result<&[usize], WeightError> {
        self.shape.as_deref().ok_or_else(|| WeightError::Missing(self.name.clone()))
    }
}

/// Work out the config from `__metadata__` and the tensor shapes. The tensors are looked up by
/// the tree's own walks ([`tree`]), run before any shape is known: the names do not depend on
/// the sizes, so the walks get zero sizes and the shapes they would expect are ignored.
fn infer_config(st: &SafeTensors, meta: &BTreeMap<String, String>) -> Result<ModelConfig, WeightError> {
    let mut find = |spec: TensorSpec, _: &()| {
        let shape = st.tensor(&spec.name).ok().map(|t| t.shape().to_vec());
        Ok::<_, WeightError>(Found { name: spec.name, shape })
    };
    let unknown_bank = TimBank { observed_frames: 0, filters: 0, kernel_size: 0 };
    // As many banks and blocks as the file has, in order: each counted by its first tensor.
    let mut found_banks = Vec::new();
    loop {
        let bank = ConvBank::default().try_map(&tree::tim_bank(found_banks.len()), &unknown_bank, &mut find)?;
        if bank.weight.shape.is_none() {
            if found_banks.is_empty() {
                return Err(WeightError::Missing(bank.weight.name));
            }
            break;
        }
        found_banks.push(bank);
    }
    let bank_count = found_banks.len();
    let mut shapes = Vec::new();
    for bank in &found_banks {
        let s = bank.weight.shape()?;
        if s.len() != 3 || s[1] != 1 {
            return Err(WeightError::Shape { name: bank.weight.name.clone(), found: s.to_vec(), expected: vec![0, 1, 0] });
        }
        shapes.push((s[0], s[2]));
    }
    // Which frames each bank reads is not in the shapes: metadata says, or it is the paper's.
    let observed: Vec<usize> = match meta.get("tim_observed_frames") {
        Some(v) => v.split(',').map(|x| x.trim().parse::<usize>()).collect::<Result<_, _>>().map_err(|e| WeightError::Metadata {
            key: "tim_observed_frames".into(),
            value: v.clone(),
            why: e.to_string(),
        })?,
        None if bank_count == PAPER_BANKS.len() => PAPER_BANKS.iter().map(|b| b.0).collect(),
        None => {
            return Err(WeightError::Metadata {
                key: "tim_observed_frames".into(),
                value: String::new(),
                why: format!("required for a TIM with {bank_count} banks (the paper's has 5)"),
            })
        }
    };
    if observed.len() != bank_count {
        return Err(WeightError::Metadata {
            key: "tim_observed_frames".into(),
            value: meta.get("tim_observed_frames").cloned().unwrap_or_default(),
            why: format!("{} entries for {bank_count} convolution banks", observed.len()),
        });
    }
    let banks: Vec<TimBank> = shapes
        .iter()
        .zip(&observed)
        .map(|(&(filters, kernel_size), &observed_frames)| TimBank { observed_frames, filters, kernel_size })
        .collect();
    let raw_frames = meta_usize(meta, "tim_raw_frames")?.unwrap_or(10);
    let (final_weight, _) = tree::final_linear((&(), &()), (0, 0), &mut find)?;
    let final_shape = final_weight.shape()?.to_vec();
    if final_shape.len() != 2 {
        return Err(WeightError::Shape { name: final_weight.name, found: final_shape, expected: vec![0, 0] });
    }
    let seq_len = final_shape[0];
    let max_observed = observed.iter().copied().max().unwrap_or(0).max(raw_frames);
    let input_n = meta_usize(meta, "input_n")?.unwrap_or(max_observed);
    let output_n = match meta_usize(meta, "output_n")? {
        Some(o) => o,
        None => seq_len.checked_sub(input_n).filter(|o| *o > 0).ok_or_else(|| WeightError::Shape {
            name: final_weight.name.clone(),
            found: final_shape.clone(),
            expected: vec![input_n + 1, final_shape[1]],
        })?,
    };
    let first_block = GcBlock::default().try_map(&tree::gc_block(0), (0, 0), &mut find)?;
    let att = &first_block.gc1.att;
    let nodes =
        *att.shape()?.first().ok_or_else(|| WeightError::Shape { name: att.name.clone(), found: vec![], expected: vec![66, 66] })?;
    let mut blocks = 0;
    while GcBlock::default().try_map(&tree::gc_block(blocks), (0, 0), &mut find)?.gc1.weight.shape.is_some() {
        blocks += 1;
    }
    let fps = meta_usize(meta, "fps")?.unwrap_or(25) as u32;
    let name = meta.get("name").cloned().unwrap_or_else(|| format!("tim-{input_n}-{output_n}"));
    // Files without `skeleton` predate CMU models: Human3.6M, or CMU by its 75 nodes.
    let skeleton = match meta.get("skeleton") {
        Some(v) => {
            let s = Skeleton::by_name(v).ok_or_else(|| WeightError::Metadata {
                key: "skeleton".into(),
                value: v.clone(),
                why: format!("known skeletons: {}", SKELETONS.map(|s| s.name).join(", ")),
            })?;
            if s.model_dim() != nodes {
                return Err(WeightError::Metadata {
                    key: "skeleton".into(),
                    value: v.clone(),
                    why: format!("the {} model has {} nodes, these weights {nodes}", s.dataset, s.model_dim()),
                });
            }
            s
        }
        None => Skeleton::by_model_dim(nodes).unwrap_or(&H36M),
    };
    let config = ModelConfig { name, input_n, output_n, nodes, raw_frames, banks, blocks, fps, bn_eps: 1e-5, skeleton };
    config.validate()?;
    Ok(config)
}

fn read_f32(st: &SafeTensors, name: &str, expected: &[usize]) -> Result<Vec<f32>, WeightError> {
    let t: TensorView = st.tensor(name).map_err(|_| WeightError::Missing(name.to_string()))?;
    if t.dtype() != Dtype::F32 {
        return Err(WeightError::Dtype { name: name.into(), found: format!("{:?}", t.dtype()) });
    }
    if t.shape() != expected {
        return Err(WeightError::Shape { name: name.into(), found: t.shape().to_vec(), expected: expected.to_vec() });
    }
    let values: Vec<f32> = t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(WeightError::NonFinite { name: name.into(), index });
    }
    Ok(values)
}

impl ModelWeights {
    pub fn load(path: &Path) -> Result<Self, WeightError> {
        let bytes = std::fs::read(path).map_err(|source| WeightError::Io { path: path.display().to_string(), source })?;
        Self::from_bytes(&bytes)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, WeightError> {
        Self::from_bytes_with(bytes, &|_| false)
    }

    /// Like [`Self::from_bytes`], tolerating extra tensors for which `extra` is true (the
    /// trainer's checkpoints keep optimiser state beside the weights).
    /// Like [`Self::from_bytes`], tolerating extra tensors for which `extra` is true (the
    /// trainer's checkpoints keep optimiser state beside the weights).
    pub fn from_bytes_with(bytes: &[u8], extra: &dyn Fn(&str) -> bool) -> Result<Self, WeightError> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| WeightError::Format(e.to_string()))?;
        let metadata: BTreeMap<String, String> =
            header.metadata().clone().map(|m: HashMap<String, String>| m.into_iter().collect()).unwrap_or_default();
        let st = SafeTensors::deserialize(bytes).map_err(|e| WeightError::Format(e.to_string()))?;
        let config = infer_config(&st, &metadata)?;
        let specs = tensor_specs(&config);
        let known: HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
        let tracked = format!(".{NUM_BATCHES_TRACKED}");
        for name in st.names() {
            if !known.contains(name) && !name.ends_with(&tracked) && !extra(name) {
                return Err(WeightError::Unexpected(name.to_string()));
            }
        }
        let mut weights = ModelWeights::skeleton(&config).try_map(&mut |spec, _| read_f32(&st, &spec.name, &spec.shape))?;
        weights.metadata = metadata;
        Ok(weights)
    }

    /// Every tensor with its spec, in the canonical order ([`tensor_specs`]). An error if the
    /// weights disagree with their config: other bank or block counts, or a tensor whose
    /// length is not its shape's.
    pub fn tensors(&self) -> Result<Vec<(TensorSpec, &[f32])>, WeightError> {
        let mut out = Vec::new();
        self.try_map(&mut |spec, values: &Vec<f32>| {
            let expected: usize = spec.shape.iter().product();
            if values.len() != expected {
                return Err(WeightError::Shape { name: spec.name, found: vec![values.len()], expected: spec.shape });
            }
            out.push((spec, values.as_slice()));
            Ok(())
        })?;
        Ok(out)
    }

    /// All tensors by reference name, in [`expected_tensors`] order.
    ///
    /// # Panics
    /// If the weights disagree with their config ([`Self::tensors`] says how), which no
    /// loaded, trained or random `ModelWeights` does: only one assembled inconsistently by hand.
    pub fn named_tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        match self.tensors() {
            Ok(tensors) => tensors.into_iter().map(|(spec, values)| (spec.name, spec.shape, values)).collect(),
            Err(e) => panic!("{e}"),
        }
    }

    /// Metadata written on export: the config, so the file alone describes the model.
    pub fn config_metadata(&self) -> BTreeMap<String, String> {
        let c = &self.config;
        let mut m = self.metadata.clone();
        m.insert("name".into(), c.name.clone());
        m.insert("input_n".into(), c.input_n.to_string());
        m.insert("output_n".into(), c.output_n.to_string());
        m.insert("fps".into(), c.fps.to_string());
        m.insert("tim_raw_frames".into(), c.raw_frames.to_string());
        // A model whose nodes are not a skeleton's predicted joints (test shapes) names none.
        if c.nodes == c.skeleton.model_dim() {
            m.insert("skeleton".into(), c.skeleton.name.to_string());
        } else {
            m.remove("skeleton");
        }
        if let Some(layout) = c.tim_layout() {
            m.insert("tim_layout".into(), layout.name());
        }
        m.insert("tim_observed_frames".into(), c.banks.iter().map(|b| b.observed_frames.to_string()).collect::<Vec<_>>().join(","));
        m
    }

    /// Serialise to safetensors with the reference names, `num_batches_tracked` (so PyTorch's
    /// `load_state_dict(strict=True)` accepts it) and `__metadata__`.
    pub fn to_safetensors(&self, num_batches_tracked: i64) -> Result<Vec<u8>, WeightError> {
        self.to_safetensors_with(num_batches_tracked, &[], BTreeMap::new())
    }

    /// Like [`Self::to_safetensors`], with extra float tensors and metadata entries.
    pub fn to_safetensors_with(
        &self,
        num_batches_tracked: i64,
        extra: &[(String, Vec<usize>, &[f32])],
        extra_metadata: BTreeMap<String, String>,
    ) -> Result<Vec<u8>, WeightError> {
        let tensors = self.tensors()?;
        let float_bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
            .into_iter()
            .map(|(spec, v)| (spec.name, spec.shape, v))
            .chain(extra.iter().map(|(n, s, v)| (n.clone(), s.clone(), *v)))
            .map(|(n, s, v)| (n, s, bytemuck::cast_slice::<f32, u8>(v).to_vec()))
            .collect();
        let tracked = num_batches_tracked.to_le_bytes().to_vec();
        let mut views: Vec<(String, TensorView)> = Vec::new();
        for (n, s, b) in &float_bytes {
            views.push((n.clone(), TensorView::new(Dtype::F32, s.clone(), b).map_err(|e| WeightError::Format(e.to_string()))?));
        }
        for bn in batchnorm_layers(&self.config) {
            views.push((
                format!("{bn}.{NUM_BATCHES_TRACKED}"),
                TensorView::new(Dtype::I64, vec![], &tracked).map_err(|e| WeightError::Format(e.to_string()))?,
            ));
        }
        let meta: HashMap<String, String> = self.config_metadata().into_iter().chain(extra_metadata).collect();
        safetensors::serialize(views, Some(meta)).map_err(|e| WeightError::Format(e.to_string()))
    }

    pub fn save(&self, path: &Path, num_batches_tracked: i64) -> Result<(), WeightError> {
        write_atomically(path, &self.to_safetensors(num_batches_tracked)?)
    }

    /// Seeded random weights with non-trivial BatchNorm statistics, for tests and benchmarks.
    pub fn random(config: &ModelConfig, seed: u32) -> Self {
        let mut rng = rand_mt::Mt::new(seed);
        let mut u = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
            (0..n).map(|_| lo + (hi - lo) * (rng.next_u32() as f32 / u32::MAX as f32)).collect()
        };
        let (k, f, t) = (config.nodes, config.features(), config.seq_len());
        let stdv = 1.0 / (f as f32).sqrt();
        let tim = config
            .banks
            .iter()
            .map(|b| {
                let s = 1.0 / (b.kernel_size as f32).sqrt();
                ConvBank { weight: u(b.filters * b.kernel_size, -s, s), bias: u(b.filters, -s, s) }
            })
            .collect();
        let bn = |u: &mut dyn FnMut(usize, f32, f32) -> Vec<f32>| BatchNorm {
            weight: u(k * f, 0.5, 1.5),
            bias: u(k * f, -0.1, 0.1),
            running_mean: u(k * f, -0.1, 0.1),
            running_var: u(k * f, 0.5, 1.5),
        };
        let bn1 = bn(&mut u);
        let mut blocks = Vec::with_capacity(config.blocks);
        for _ in 0..config.blocks {
            let gc = |u: &mut dyn FnMut(usize, f32, f32) -> Vec<f32>| GraphConv {
                weight: u(f * f, -stdv, stdv),
                att: u(k * k, -stdv, stdv),
                bias: u(f, -stdv, stdv),
            };
            let gc1 = gc(&mut u);
            let bn1 = bn(&mut u);
            let gc2 = gc(&mut u);
            let bn2 = bn(&mut u);
            blocks.push(GcBlock { gc1, bn1, gc2, bn2 });
        }
        let final_weight = u(t * f, -stdv, stdv);
        let final_bias = u(t, -stdv, stdv);
        ModelWeights { config: config.clone(), tim, bn1, blocks, final_weight, final_bias, metadata: BTreeMap::new() }
    }
}

/// Write then rename, so a crash never leaves a half-written file behind.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), WeightError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let io = |source| WeightError::Io { path: path.display().to_string(), source };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
