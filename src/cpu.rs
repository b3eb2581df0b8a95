//! The CPU backend: the reference the GPU path is tested against, and the fallback where no
//! GPU is. It is built around a few dense products per layer so that it is also fast:
//!
//! Activations live node-major, `h[k][b][f]` (nodes, batch, features). Then `X @ W` is one
//! (nodes * batch, F) x (F, F) product, and the adjacency `A @ S` for the whole batch is one
//! (nodes, nodes) x (nodes, batch * F) product, with no transposes in between. Each
//! graph convolution's bias and the following eval-mode BatchNorm fold into one per-element
//! affine computed at load, applied with tanh (and the residual) in one pass.

use std::sync::Mutex;

use rayon::prelude::*;

use crate::backend::{Backend, BackendError};
use crate::config::ModelConfig;
use crate::linalg::{matmul, matmul_pair, Pair, View};
use crate::weights::{Affine, ModelWeights};

/// Batches smaller than this run on one thread.
const SMALL_BATCH: usize = 8;

struct Layer {
    /// (F, F) row-major, `x @ weight`.
    weight: Vec<f32>,
    /// (nodes, nodes) row-major.
    att: Vec<f32>,
    /// Bias and BatchNorm folded.
    affine: Affine,
}

/// Scratch buffers reused across calls, sized for the largest batch seen so far.
#[derive(Default)]
struct Scratch {
    h: Vec<f32>,
    s: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// The spinning helper thread for small batches, started on first use.
    pair: Option<Pair>,
}

pub struct CpuBackend {
    config: ModelConfig,
    tim: Vec<(Vec<f32>, Vec<f32>)>,
    /// The first BatchNorm, folded.
    bn1: Affine,
    /// Two layers per block: gc1 (+bn1, tanh), gc2 (+bn2, tanh, + residual).
    layers: Vec<Layer>,
    final_weight: Vec<f32>,
    final_bias: Vec<f32>,
    scratch: Mutex<Scratch>,
    threads: usize,
}

impl CpuBackend {
    pub fn new(weights: &ModelWeights) -> Self {
        let c = weights.config.clone();
        let folded = weights.folded();
        let layers =
            folded.layers.into_iter().map(|l| Layer { weight: l.weight.to_vec(), att: l.att.to_vec(), affine: l.affine }).collect();
        CpuBackend {
            tim: weights.tim.iter().map(|t| (t.weight.clone(), t.bias.clone())).collect(),
            bn1: folded.bn1,
            layers,
            final_weight: weights.final_weight.clone(),
            final_bias: weights.final_bias.clone(),
            scratch: Mutex::new(Scratch::default()),
            threads: rayon::current_num_threads(),
            config: c,
        }
    }

    /// TIM features of one node's observed trajectory into `out` (length F).
    fn tim_features(&self, seq: &[f32], out: &mut [f32]) {
        let c = &self.config;
        let n = seq.len();
        out[..c.raw_frames].copy_from_slice(&seq[n - c.raw_frames..]);
        let mut o = c.raw_frames;
        for (bank, (w, bias)) in c.banks.iter().zip(&self.tim) {
            let window = &seq[n - bank.observed_frames..];
            for f in 0..bank.filters {
                let taps = &w[f * bank.kernel_size..(f + 1) * bank.kernel_size];
                for t in 0..bank.positions() {
                    let acc: f32 = taps.iter().zip(&window[t..]).map(|(a, b)| a * b).sum();
                    out[o] = bias[f] + acc;
                    o += 1;
                }
            }
        }
    }

    fn forward_into(&self, input: &[f32], batch: usize, sc: &mut Scratch) -> Vec<f32> {
        let c = &self.config;
        let (k, f, t, n_in) = (c.nodes, c.features(), c.seq_len(), c.input_n);
        let rows = k * batch;
        for buf in [&mut sc.h, &mut sc.s, &mut sc.y] {
            if buf.len() < rows * f {
                buf.resize(rows * f, 0.0);
            }
        }
        if sc.z.len() < rows * t {
            sc.z.resize(rows * t, 0.0);
        }
        // Below this batch, waking a pool thread for each of the 50 products costs more than it
        // saves (measured: batch 1 at 2.9 ms on one thread, 3.7 ms on two through the pool), so
        // small batches split each product with a helper thread that spins between them.
        if batch < SMALL_BATCH && self.threads > 1 && sc.pair.is_none() {
            sc.pair = Pair::new().ok();
        }
        let pair = if batch < SMALL_BATCH { sc.pair.as_ref() } else { None };
        let threads = if batch < SMALL_BATCH { 1 } else { self.threads };
        let mm = |dst: &mut [f32], lhs: View, rhs: View| match pair {
            Some(p) => matmul_pair(dst, lhs, rhs, false, p),
            None => matmul(dst, lhs, rhs, false, threads),
        };
        let (h, s, y, z) = (&mut sc.h[..rows * f], &mut sc.s[..rows * f], &mut sc.y[..rows * f], &mut sc.z[..rows * t]);

        // TIM, then the first BatchNorm + tanh. Row r = node * batch + b.
        h.par_chunks_mut(f).enumerate().for_each(|(r, out)| {
            let (node, b) = (r / batch, r % batch);
            let seq = &input[(b * k + node) * n_in..(b * k + node + 1) * n_in];
            self.tim_features(seq, out);
            let off = node * f;
            affine_tanh(out, &self.bn1.scale[off..off + f], &self.bn1.shift[off..off + f]);
        });

        for (i, layer) in self.layers.iter().enumerate() {
            // Even layers (gc1) read the block input `h` and write `y`; odd layers (gc2) read
            // `y` and add their output to `h`, which is the residual.
            let second = i % 2 == 1;
            let src: &[f32] = if second { y } else { h };
            mm(s, View::new(src, rows, f), View::new(&layer.weight, f, f));
            // y = A @ s, with s viewed as (nodes, batch * F).
            mm(y, View::new(&layer.att, k, k), View::new(s, k, batch * f));
            let affine = &layer.affine;
            let per_node = batch * f;
            // Each node's block of rows shares one row of scale and shift.
            let epilogue = |node: usize, dst: &mut [f32], src: Option<&[f32]>| {
                let (a, b) = (&affine.scale[node * f..(node + 1) * f], &affine.shift[node * f..(node + 1) * f]);
                match src {
                    Some(yn) => dst.chunks_mut(f).zip(yn.chunks(f)).for_each(|(hr, yr)| add_affine_tanh(hr, yr, a, b)),
                    None => dst.chunks_mut(f).for_each(|yr| affine_tanh(yr, a, b)),
                }
            };
            // Small batches run the element-wise pass on one thread: it is too short to split.
            let parallel = rows * f >= 1 << 16;
            match (second, parallel) {
                (true, true) => h
                    .par_chunks_mut(per_node)
                    .zip(y.par_chunks(per_node))
                    .enumerate()
                    .for_each(|(node, (hn, yn))| epilogue(node, hn, Some(yn))),
                (true, false) => {
                    h.chunks_mut(per_node).zip(y.chunks(per_node)).enumerate().for_each(|(node, (hn, yn))| epilogue(node, hn, Some(yn)))
                }
                (false, true) => y.par_chunks_mut(per_node).enumerate().for_each(|(node, yn)| epilogue(node, yn, None)),
                (false, false) => y.chunks_mut(per_node).enumerate().for_each(|(node, yn)| epilogue(node, yn, None)),
            }
        }

        // z = h @ final.weight^T: (rows, F) x (F, T).
        mm(z, View::new(h, rows, f), View::new(&self.final_weight, t, f).t());
        let mut out = vec![0.0f32; batch * k * t];
        out.par_chunks_mut(k * t).enumerate().for_each(|(b, seq_out)| {
            for node in 0..k {
                let last = input[(b * k + node) * n_in + n_in - 1];
                let zr = &z[(node * batch + b) * t..(node * batch + b + 1) * t];
                for (j, o) in seq_out[node * t..(node + 1) * t].iter_mut().enumerate() {
                    *o = zr[j] + self.final_bias[j] + last;
                }
            }
        });
        out
    }
}

/// Compile `$body` (a call of an `#[inline(always)]` function) once for AVX-512, once for
/// AVX2 + FMA and once for the baseline, and run the best one this CPU supports. The loops
/// are written plainly; the compiler vectorises each copy for its instruction set.
macro_rules! dispatch_simd {
    ($vis:vis fn $name:ident ($($arg:ident: $ty:ty),*) => $body:ident) => {
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { $body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the instructions this copy was compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}
/// For the native trainer's fused passes (`train::native`).
#[cfg(feature = "train")]
pub(crate) use dispatch_simd;

#[inline(always)]
fn affine_tanh_body(x: &mut [f32], scale: &[f32], shift: &[f32]) {
    let n = x.len().min(scale.len()).min(shift.len());
    let (x, scale, shift) = (&mut x[..n], &scale[..n], &shift[..n]);
    for i in 0..n {
        x[i] = fast_tanh(x[i] * scale[i] + shift[i]);
    }
}

#[inline(always)]
fn add_affine_tanh_body(acc: &mut [f32], x: &[f32], scale: &[f32], shift: &[f32]) {
    let n = acc.len().min(x.len()).min(scale.len()).min(shift.len());
    let (acc, x, scale, shift) = (&mut acc[..n], &x[..n], &scale[..n], &shift[..n]);
    for i in 0..n {
        acc[i] += fast_tanh(x[i] * scale[i] + shift[i]);
    }
}

// `x = tanh(x * scale + shift)`, element by element.
dispatch_simd!(pub fn affine_tanh(x: &mut [f32], scale: &[f32], shift: &[f32]) => affine_tanh_body);
// `acc += tanh(x * scale + shift)`: the second layer of a block plus its residual.
dispatch_simd!(pub fn add_affine_tanh(acc: &mut [f32], x: &[f32], scale: &[f32], shift: &[f32]) => add_affine_tanh_body);

/// tanh as a 13/6 rational polynomial (the form Eigen uses for float), clamped where tanh
/// is within an ulp of 1. Accurate to a few float ulps and branch-free, so loops vectorise.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = -2.760_768_5e-16_f32;
    p = p * x2 + 2.000_188e-13;
    p = p * x2 + -8.604_672e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    p *= x;
    let mut q = 1.198_258_4e-6_f32;
    q = q * x2 + 1.185_347_1e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525e-3;
    p / q
}

impl Backend for CpuBackend {
    fn kind(&self) -> crate::backend::RunningKind {
        crate::backend::RunningKind::Cpu
    }
    fn device_name(&self) -> String {
        format!("CPU ({} threads)", self.threads)
    }
    fn config(&self) -> &ModelConfig {
        &self.config
    }
    fn forward_batch(&self, input: &[f32], batch: usize) -> Result<Vec<f32>, BackendError> {
        match self.scratch.try_lock() {
            Ok(mut sc) => Ok(self.forward_into(input, batch, &mut sc)),
            // Another caller holds the shared scratch: use a private one rather than wait.
            Err(_) => Ok(self.forward_into(input, batch, &mut Scratch::default())),
        }
    }
}
