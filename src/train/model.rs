//! TIM-GCN in candle, for training. Defined once, with the same node-major layout as the CPU
//! backend (`(nodes, batch, features)`), so each graph convolution is two large products for
//! the whole batch: `X @ W` over all (node, sequence) rows and `A @ S` with S viewed as
//! (nodes, batch * features). The TIM banks are one product too: every bank is a banded
//! (Toeplitz) matrix built from its filters, concatenated with the raw-frame selection.

use candle_core::{DType, Device, Result, Tensor, Var};

use crate::config::ModelConfig;
use crate::weights::{BatchNorm, ConvBank, GcBlock, GraphConv, ModelWeights};

use super::params::{trainable_values, ParamIndex};

/// A BatchNorm1d over the flattened (node, feature) vector: trainable scale and shift, and
/// running statistics updated outside the graph.
pub struct Norm {
    pub weight: Var,
    pub bias: Var,
    pub running_mean: Tensor,
    pub running_var: Tensor,
}

pub struct Gc {
    pub weight: Var,
    pub att: Var,
    pub bias: Var,
}

pub struct Block {
    pub gc1: Gc,
    pub bn1: Norm,
    pub gc2: Gc,
    pub bn2: Norm,
}

pub struct TimGcn {
    pub config: ModelConfig,
    pub conv_weight: Vec<Var>,
    pub conv_bias: Vec<Var>,
    pub bn1: Norm,
    pub blocks: Vec<Block>,
    pub final_weight: Var,
    pub final_bias: Var,
    /// Per bank, (kernel, input_n * positions) 0/1 selection that turns filters into a banded matrix.
    bank_select: Vec<Tensor>,
    /// (input_n, raw_frames) selection of the raw frames.
    raw_select: Tensor,
    /// The same `Var`s as the fields above, in [`ParamIndex`] order.
    vars: Vec<Var>,
    device: Device,
}

/// Dropout masks for one training step, one per tanh inside the blocks, already scaled.
pub type Masks = Vec<Tensor>;

fn var(v: &[f32], shape: &[usize], dev: &Device) -> Result<Var> {
    Var::from_tensor(&Tensor::from_slice(v, shape, dev)?)
}

/// Makes the model's `Var`s from the trainer-ordered parameter values and keeps each at its
/// position, so that [`TimGcn::vars`] has the native engine's order by construction.
struct VarMaker<'a> {
    values: Vec<&'a [f32]>,
    slots: Vec<Option<Var>>,
    device: &'a Device,
}

impl VarMaker<'_> {
    fn var(&mut self, i: usize, shape: &[usize]) -> Result<Var> {
        let v = var(self.values[i], shape, self.device)?;
        self.slots[i] = Some(v.clone());
        Ok(v)
    }

    fn finish(self, idx: &ParamIndex) -> Result<Vec<Var>> {
        let named = |(i, slot): (usize, Option<Var>)| {
            slot.ok_or_else(|| candle_core::Error::Msg(format!("{} has no place in the model", idx.name(i))))
        };
        self.slots.into_iter().enumerate().map(named).collect()
    }
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl Norm {
    /// Scale and shift from parameters `(w, b)`, the running statistics from `stats`.
    fn new(vars: &mut VarMaker, (w, b): (usize, usize), stats: &BatchNorm, k: usize, f: usize) -> Result<Self> {
        Ok(Norm {
            weight: vars.var(w, &[k, 1, f])?,
            bias: vars.var(b, &[k, 1, f])?,
            running_mean: Tensor::from_slice(&stats.running_mean, (k, 1, f), vars.device)?,
            running_var: Tensor::from_slice(&stats.running_var, (k, 1, f), vars.device)?,
        })
    }

    fn export(&self) -> Result<BatchNorm> {
        Ok(BatchNorm {
            weight: to_vec(self.weight.as_tensor())?,
            bias: to_vec(self.bias.as_tensor())?,
            running_mean: to_vec(&self.running_mean)?,
            running_var: to_vec(&self.running_var)?,
        })
    }

    /// `x`: (nodes, batch, F). Training mode normalises with the batch statistics and updates
    /// the running ones as PyTorch does (momentum 0.1, unbiased variance for the estimate).
    fn forward(&mut self, x: &Tensor, train: bool, eps: f64) -> Result<Tensor> {
        let (mean, var) = if train {
            let b = x.dim(1)?;
            let mean = x.mean_keepdim(1)?;
            let centered = x.broadcast_sub(&mean)?;
            let var = centered.sqr()?.mean_keepdim(1)?;
            let unbiased = (var.detach() * (b as f64 / (b as f64 - 1.0).max(1.0)))?;
            self.running_mean = ((&self.running_mean * 0.9)? + (mean.detach() * 0.1)?)?.detach();
            self.running_var = ((&self.running_var * 0.9)? + (unbiased * 0.1)?)?.detach();
            let inv = (var + eps)?.sqrt()?.recip()?;
            return centered.broadcast_mul(&inv)?.broadcast_mul(self.weight.as_tensor())?.broadcast_add(self.bias.as_tensor());
        } else {
            (self.running_mean.clone(), self.running_var.clone())
        };
        let inv = (var + eps)?.sqrt()?.recip()?;
        x.broadcast_sub(&mean)?.broadcast_mul(&inv)?.broadcast_mul(self.weight.as_tensor())?.broadcast_add(self.bias.as_tensor())
    }
}

impl Gc {
    /// Block layer `l`'s graph convolution.
    fn new(vars: &mut VarMaker, idx: &ParamIndex, l: usize, k: usize, f: usize) -> Result<Self> {
        Ok(Gc {
            weight: vars.var(idx.gc_w(l), &[f, f])?,
            att: vars.var(idx.gc_att(l), &[k, k])?,
            bias: vars.var(idx.gc_bias(l), &[1, 1, f])?,
        })
    }

    fn export(&self) -> Result<GraphConv> {
        Ok(GraphConv { weight: to_vec(self.weight.as_tensor())?, att: to_vec(self.att.as_tensor())?, bias: to_vec(self.bias.as_tensor())? })
    }

    /// `att @ (x @ W) + bias` for the whole batch; `x`: (nodes, batch, F).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (k, b, f) = x.dims3()?;
        let s = x.reshape((k * b, f))?.matmul(self.weight.as_tensor())?;
        let y = self.att.as_tensor().matmul(&s.reshape((k, b * f))?)?;
        y.reshape((k, b, f))?.broadcast_add(self.bias.as_tensor())
    }
}

impl TimGcn {
    pub fn from_weights(w: &ModelWeights, device: &Device) -> Result<Self> {
        let c = w.config.clone();
        let (k, f, t, n_in) = (c.nodes, c.features(), c.seq_len(), c.input_n);
        let mut bank_select = Vec::new();
        for bank in &c.banks {
            let p = bank.positions();
            let mut sel = vec![0f32; bank.kernel_size * n_in * p];
            for j in 0..bank.kernel_size {
                for pos in 0..p {
                    let frame = n_in - bank.observed_frames + pos + j;
                    sel[(j * n_in + frame) * p + pos] = 1.0;
                }
            }
            bank_select.push(Tensor::from_vec(sel, (bank.kernel_size, n_in * p), device)?);
        }
        let mut raw = vec![0f32; n_in * c.raw_frames];
        for i in 0..c.raw_frames {
            raw[(n_in - c.raw_frames + i) * c.raw_frames + i] = 1.0;
        }
        let raw_select = Tensor::from_vec(raw, (n_in, c.raw_frames), device)?;
        let idx = ParamIndex::new(&c);
        let mut vars = VarMaker { values: trainable_values(w), slots: vec![None; idx.len()], device };
        let mut conv_weight = Vec::new();
        let mut conv_bias = Vec::new();
        for (i, bank) in c.banks.iter().enumerate() {
            conv_weight.push(vars.var(idx.conv_w(i), &[bank.filters, bank.kernel_size])?);
            conv_bias.push(vars.var(idx.conv_b(i), &[bank.filters, 1])?);
        }
        let bn1 = Norm::new(&mut vars, (idx.bn1_w(), idx.bn1_b()), &w.bn1, k, f)?;
        let mut blocks = Vec::new();
        for (i, b) in w.blocks.iter().enumerate() {
            let (l1, l2) = (2 * i, 2 * i + 1);
            blocks.push(Block {
                gc1: Gc::new(&mut vars, &idx, l1, k, f)?,
                bn1: Norm::new(&mut vars, (idx.bn_w(l1), idx.bn_b(l1)), &b.bn1, k, f)?,
                gc2: Gc::new(&mut vars, &idx, l2, k, f)?,
                bn2: Norm::new(&mut vars, (idx.bn_w(l2), idx.bn_b(l2)), &b.bn2, k, f)?,
            });
        }
        let final_weight = vars.var(idx.final_w(), &[t, f])?;
        let final_bias = vars.var(idx.final_b(), &[1, t])?;
        Ok(TimGcn {
            bn1,
            blocks,
            final_weight,
            final_bias,
            conv_weight,
            conv_bias,
            bank_select,
            raw_select,
            vars: vars.finish(&idx)?,
            device: device.clone(),
            config: c,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every trainable parameter, in [`ParamIndex`] order (the optimiser's, the checkpoint's
    /// and the native engine's).
    pub fn vars(&self) -> Vec<Var> {
        self.vars.clone()
    }

    /// Running statistics, in a fixed order (for checkpoints).
    pub fn running_stats(&mut self) -> Vec<&mut Tensor> {
        let mut v = vec![&mut self.bn1.running_mean, &mut self.bn1.running_var];
        for b in &mut self.blocks {
            v.push(&mut b.bn1.running_mean);
            v.push(&mut b.bn1.running_var);
            v.push(&mut b.bn2.running_mean);
            v.push(&mut b.bn2.running_var);
        }
        v
    }

    /// (input_n, F) matrix and (F) bias of the whole TIM: raw frames, then each bank's
    /// outputs filter-major.
    fn tim_matrix(&self) -> Result<(Tensor, Tensor)> {
        let c = &self.config;
        let n_in = c.input_n;
        let mut mats = vec![self.raw_select.clone()];
        let mut biases = vec![Tensor::zeros(c.raw_frames, DType::F32, &self.device)?];
        for ((bank, w), (b, sel)) in c.banks.iter().zip(&self.conv_weight).zip(self.conv_bias.iter().zip(&self.bank_select)) {
            let p = bank.positions();
            // m[fi, t, pos] = sum_j w[fi, j] * sel[j, t, pos]
            let m = w.as_tensor().matmul(sel)?.reshape((bank.filters, n_in, p))?;
            mats.push(m.permute((1, 0, 2))?.reshape((n_in, bank.filters * p))?);
            biases.push(b.as_tensor().broadcast_as((bank.filters, p))?.reshape(bank.filters * p)?);
        }
        Ok((Tensor::cat(&mats, 1)?, Tensor::cat(&biases, 0)?))
    }

    /// Forward pass. `x`: (nodes * batch, input_n), row `node * batch + b`. Returns
    /// (nodes, batch, seq_len). `masks` (training) holds one dropout mask per tanh in the
    /// blocks; `None` is eval mode (running statistics, no dropout).
    pub fn forward(&mut self, x: &Tensor, batch: usize, masks: Option<&Masks>) -> Result<Tensor> {
        let c = self.config.clone();
        let (k, f, t, n_in) = (c.nodes, c.features(), c.seq_len(), c.input_n);
        let eps = c.bn_eps as f64;
        let train = masks.is_some();
        let (m, bias) = self.tim_matrix()?;
        let h = x.matmul(&m)?.broadcast_add(&bias)?.reshape((k, batch, f))?;
        let mut h = self.bn1.forward(&h, train, eps)?.tanh()?;
        for (i, blk) in self.blocks.iter_mut().enumerate() {
            let mut y = blk.bn1.forward(&blk.gc1.forward(&h)?, train, eps)?.tanh()?;
            if let Some(m) = masks {
                y = (y * &m[2 * i])?;
            }
            let mut y = blk.bn2.forward(&blk.gc2.forward(&y)?, train, eps)?.tanh()?;
            if let Some(m) = masks {
                y = (y * &m[2 * i + 1])?;
            }
            h = (y + h)?;
        }
        let z = h.reshape((k * batch, f))?.matmul(&self.final_weight.as_tensor().t()?)?.broadcast_add(self.final_bias.as_tensor())?;
        let last = x.narrow(1, n_in - 1, 1)?;
        z.broadcast_add(&last)?.reshape((k, batch, t))
    }

    /// Mean over sequences, frames and joints of the 3-D distance between `pred` and
    /// `target`, both (nodes, batch, seq_len) with nodes = joints x xyz.
    pub fn loss(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
        let (k, b, t) = pred.dims3()?;
        let d = (pred - target)?.reshape((k / 3, 3, b, t))?;
        // The tiny offset keeps the gradient finite where a coordinate is predicted exactly.
        (d.sqr()?.sum(1)? + 1e-12)?.sqrt()?.mean_all()
    }

    pub fn export(&self) -> Result<ModelWeights> {
        Ok(ModelWeights {
            config: self.config.clone(),
            tim: self
                .conv_weight
                .iter()
                .zip(&self.conv_bias)
                .map(|(w, b)| Ok(ConvBank { weight: to_vec(w.as_tensor())?, bias: to_vec(b.as_tensor())? }))
                .collect::<Result<_>>()?,
            bn1: self.bn1.export()?,
            blocks: self
                .blocks
                .iter()
                .map(|b| Ok(GcBlock { gc1: b.gc1.export()?, bn1: b.bn1.export()?, gc2: b.gc2.export()?, bn2: b.bn2.export()? }))
                .collect::<Result<_>>()?,
            final_weight: to_vec(self.final_weight.as_tensor())?,
            final_bias: to_vec(self.final_bias.as_tensor())?,
            metadata: Default::default(),
        })
    }
}

/// The reference initialisation (`reset_parameters` of the authors' layers and PyTorch's
/// defaults for Conv1d, Linear and BatchNorm), from a seed.
pub fn init_weights(config: &ModelConfig, seed: u64) -> ModelWeights {
    let mut rng = crate::train::rng::SplitMix64::new(seed ^ 0x7431_6763_6e00);
    let mut uniform = |n: usize, bound: f32| -> Vec<f32> { (0..n).map(|_| (rng.next_f32() * 2.0 - 1.0) * bound).collect() };
    let (k, f, t) = (config.nodes, config.features(), config.seq_len());
    let tim = config
        .banks
        .iter()
        .map(|b| {
            // Conv1d(1, filters, kernel): kaiming-uniform(a = sqrt 5) gives bound 1/sqrt(fan_in).
            let bound = 1.0 / (b.kernel_size as f32).sqrt();
            ConvBank { weight: uniform(b.filters * b.kernel_size, bound), bias: uniform(b.filters, bound) }
        })
        .collect();
    let bn =
        || BatchNorm { weight: vec![1.0; k * f], bias: vec![0.0; k * f], running_mean: vec![0.0; k * f], running_var: vec![1.0; k * f] };
    let stdv = 1.0 / (f as f32).sqrt();
    let gc = |u: &mut dyn FnMut(usize, f32) -> Vec<f32>| GraphConv { weight: u(f * f, stdv), att: u(k * k, stdv), bias: u(f, stdv) };
    let mut blocks = Vec::new();
    for _ in 0..config.blocks {
        let gc1 = gc(&mut uniform);
        let gc2 = gc(&mut uniform);
        blocks.push(GcBlock { gc1, bn1: bn(), gc2, bn2: bn() });
    }
    let bound = 1.0 / (f as f32).sqrt();
    let final_weight = uniform(t * f, bound);
    let final_bias = uniform(t, bound);
    ModelWeights { config: config.clone(), tim, bn1: bn(), blocks, final_weight, final_bias, metadata: Default::default() }
}

/// Dropout masks for one step, drawn from a counter-based generator keyed by (seed, step),
/// so a resumed run draws exactly the masks the uninterrupted run would have. One mask per
/// tanh inside the blocks, (nodes, batch, F), already scaled by 1 / (1 - p).
pub fn dropout_mask_values(config: &ModelConfig, batch: usize, p: f32, seed: u64, step: u64) -> Vec<Vec<f32>> {
    use rayon::prelude::*;
    let n = config.nodes * batch * config.features();
    let keep = 1.0 / (1.0 - p);
    let stream = crate::train::rng::SplitMix64::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step);
    // The masks take consecutive stretches of one stream; each mask jumps to its stretch, so
    // they are drawn in parallel (this ran on one thread, with both cores' work waiting on it).
    let draws_per_mask = if p == 0.5 { n.div_ceil(64) } else { n } as u64;
    (0..2 * config.blocks)
        .into_par_iter()
        .map(|l| {
            let mut rng = stream.skipped(l as u64 * draws_per_mask);
            if p == 0.0 {
                return vec![keep; n];
            }
            let mut mask = Vec::with_capacity(n);
            if p == 0.5 {
                // One random bit per element, applied without a branch: a branch on a random
                // bit mispredicts half the time.
                while mask.len() < n {
                    let bits = rng.next_u64();
                    let chunk = (n - mask.len()).min(64);
                    mask.extend((0..chunk).map(|i| keep * (bits >> i & 1) as f32));
                }
            } else {
                mask.extend((0..n).map(|_| if rng.next_f32() < p { 0.0 } else { keep }));
            }
            mask
        })
        .collect()
}

/// The same masks as candle tensors.
pub fn masks_to_tensors(config: &ModelConfig, batch: usize, masks: Vec<Vec<f32>>, device: &Device) -> Result<Masks> {
    masks.into_iter().map(|m| Tensor::from_vec(m, (config.nodes, batch, config.features()), device)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The masks are part of a checkpoint's future: a run resumed by a newer binary must draw
    /// the masks the old one would have. The expected values come from an independent
    /// re-implementation of the stream (SplitMix64 keyed by seed and step, one 64-bit draw per
    /// 64 elements, bit i of a draw keeps element i).
    #[test]
    fn dropout_mask_stream_is_pinned() {
        let config = ModelConfig::paper(10, 25);
        let masks = dropout_mask_values(&config, 1, 0.5, 1, 0);
        assert_eq!(masks.len(), 24);
        let kept = |m: &[f32]| m.iter().filter(|&&v| v != 0.0).count();
        assert!(masks.iter().flatten().all(|&v| v == 0.0 || v == 2.0));
        assert_eq!(kept(&masks[0]), 7287);
        assert_eq!(kept(&masks[23]), 7310);
        assert_eq!(masks.iter().map(|m| kept(m)).sum::<usize>(), 176_331);
        let first: Vec<u8> = masks[0][..16].iter().map(|&v| (v != 0.0) as u8).collect();
        assert_eq!(first, [0, 0, 1, 0, 1, 1, 1, 1, 1, 0, 1, 0, 0, 1, 1, 0]);
        let last: Vec<u8> = masks[23][masks[23].len() - 8..].iter().map(|&v| (v != 0.0) as u8).collect();
        assert_eq!(last, [1, 1, 1, 0, 0, 0, 0, 0]);
    }
}
