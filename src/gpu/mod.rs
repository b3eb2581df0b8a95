//! The GPU backend: the TIM-GCN forward as WGSL compute kernels through wgpu.
//!
//! One forward of a batch (or of each slice of a batch too large for one pass) is one queue
//! submission: copy the input in, the TIM + BatchNorm + tanh kernel, two tiled matmuls per graph
//! convolution (`X @ W`, then `A @ S` with bias, BatchNorm, tanh and, for the second layer of a
//! block, the residual fused in), the final linear layer with the last observed frame, copy
//! the output out. Activations use the CPU backend's node-major layout `h[k][b][f]`, so
//! `X @ W` is one (nodes * batch, F) x (F, F) product and `A @ S` one (nodes, nodes) x
//! (nodes, batch * F) product; they never leave the GPU. Weights are uploaded once at load.
//! Activation, upload and readback buffers and bind groups are kept between calls and rebuilt
//! only when a larger batch arrives; the upload buffer stays mapped between calls and carries
//! the dispatches' uniforms ahead of the input, so a call allocates no GPU memory or staging.
//!
//! A batch larger than the adapter's limits allow in one pass (storage binding size, buffer
//! size, workgroups per dimension, 32-bit indices) or than `max_batch_per_pass` is split into
//! several passes; see [`GpuBackend::max_batch_per_pass`].

pub mod adapter;
mod bindings;
mod context;
mod uniforms;

use std::num::NonZeroU64;
use std::sync::{Arc, Mutex, PoisonError};

use wgpu::util::DeviceExt;
use wgpu::{BindGroup, Buffer, BufferUsages};

pub use context::GpuContext;
use context::{FINAL_TILE, MATMUL_BN, MATMUL_TM, TIM_WG};
use uniforms::{Epilogue, FinalParams, MatmulParams, PassUniforms, Slot, TimParams, PARAMS_BYTES};

use crate::backend::{Backend, BackendError};
use crate::config::ModelConfig;
use crate::weights::tree::input_norm;
use crate::weights::ModelWeights;

/// The largest batch one pass takes unless `GpuOptions::max_batch_per_pass` or the adapter's
/// limits say otherwise: past this the GPU is saturated and bigger passes only cost memory.
pub const DEFAULT_MAX_BATCH_PER_PASS: usize = 4096;

/// How to open the GPU backend. The default takes the best hardware adapter and no software
/// one; `backend::open` allows software for `--backend gpu`.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Split batches into passes of at most this many sequences (the adapter's limits may
    /// lower it further). `None`: [`DEFAULT_MAX_BATCH_PER_PASS`].
    pub max_batch_per_pass: Option<usize>,
    /// Pick the adapter whose name contains this (case-insensitive).
    pub adapter: Option<String>,
    /// Accept a software adapter (llvmpipe, SwiftShader, ...).
    pub allow_software: bool,
    /// How long one pass may run on the device before the backend gives up on it and reports
    /// the device lost (a driver that hangs without saying so must not block a forward, or the
    /// server's batcher, for ever). `None`: [`WAIT_BASE`] + [`WAIT_PER_SEQUENCE`] per sequence.
    pub wait_timeout: Option<std::time::Duration>,
}

/// The default wait for a pass: far beyond any healthy device, software ones included
/// (llvmpipe on two cores needs about 0.25 s a sequence), so only a hang reaches it.
pub const WAIT_BASE: std::time::Duration = std::time::Duration::from_secs(30);
pub const WAIT_PER_SEQUENCE: std::time::Duration = std::time::Duration::from_secs(1);

struct LayerBuffers {
    weight: Buffer,
    att: Buffer,
    scale: Buffer,
    shift: Buffer,
}

/// Everything uploaded at load.
struct Weights {
    feats: Buffer,
    taps: Buffer,
    /// The first BatchNorm, folded.
    bn1_scale: Buffer,
    bn1_shift: Buffer,
    layers: Vec<LayerBuffers>,
    final_weight: Buffer,
    final_bias: Buffer,
    params: Buffer,
    params_stride: u64,
}

/// Buffers and bind groups sized for `capacity` sequences.
struct Activations {
    capacity: usize,
    input: Buffer,
    /// h, s, y (rows x F each): used only through the bind groups, owned here.
    _hidden: [Buffer; 3],
    out: Buffer,
    /// MAP_WRITE staging, kept mapped between calls: the uniforms of every dispatch
    /// (`params_bytes`), then the input.
    upload: Buffer,
    upload_mapped: bool,
    /// MAP_READ staging for the output.
    readback: Buffer,
    tim_bg: BindGroup,
    /// Per layer: the `X @ W` and the `A @ S` bind groups.
    layer_bgs: Vec<[BindGroup; 2]>,
    final_bg: BindGroup,
}

#[derive(Default)]
struct State {
    acts: Option<Activations>,
    /// Outcome of the last map_async callbacks: readback, upload.
    read_done: Arc<Mutex<Option<bool>>>,
    upload_done: Arc<Mutex<Option<bool>>>,
}

pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    config: ModelConfig,
    max_batch_per_pass: usize,
    wait_timeout: Option<std::time::Duration>,
    weights: Weights,
    state: Mutex<State>,
}

fn u32_of(v: usize, what: &str) -> Result<u32, BackendError> {
    u32::try_from(v).map_err(|_| BackendError::Device(format!("{what} = {v} does not fit the kernels' 32-bit indices")))
}

/// Wait for queued work with wgpu's own blocking poll, at most `timeout`. A device that does
/// not finish in time is marked lost: its buffers may still be in use, so nothing on it is
/// trusted again, and the server falls back to the CPU as for any lost device.
fn wait(ctx: &GpuContext, index: Option<wgpu::SubmissionIndex>, timeout: std::time::Duration, what: &str) -> Result<(), BackendError> {
    match ctx.device.poll(wgpu::PollType::Wait { submission_index: index, timeout: Some(timeout) }) {
        Ok(_) => Ok(()),
        Err(wgpu::PollError::Timeout) => {
            let why = format!("the GPU did not finish {what} within {:.1} s", timeout.as_secs_f64());
            tracing::error!("{why}; treating the device as lost");
            ctx.mark_lost(&why);
            Err(BackendError::DeviceLost(why))
        }
        Err(e) => Err(BackendError::Device(format!("waiting for the GPU: {e}"))),
    }
}

/// The result of a `map_async` whose submission is complete. Its callback may not have run
/// yet when our own wait returns: with several threads polling one device, another thread's
/// poll can be the one that runs it. So poll until it has, within a generous bound.
fn mapped(device: &wgpu::Device, flag: &Mutex<Option<bool>>) -> Result<bool, BackendError> {
    let start = std::time::Instant::now();
    loop {
        if let Some(ok) = *flag.lock().unwrap_or_else(PoisonError::into_inner) {
            return Ok(ok);
        }
        if start.elapsed() > std::time::Duration::from_secs(60) {
            return Err(BackendError::Device("a finished buffer mapping was never reported".into()));
        }
        device.poll(wgpu::PollType::Poll).map_err(|e| BackendError::Device(format!("polling the GPU: {e}")))?;
        std::thread::yield_now();
    }
}

/// Run `f` inside out-of-memory and validation error scopes.
fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T, BackendError> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let value = f();
    let v = pollster::block_on(validation.pop());
    let o = pollster::block_on(oom.pop());
    if let Some(e) = o {
        return Err(BackendError::OutOfMemory(format!("{what}: {e}")));
    }
    if let Some(e) = v {
        return Err(BackendError::Device(format!("{what}: {e}")));
    }
    Ok(value)
}

/// Index into [`MATMUL_TM`] for a product with `m` rows: 4 rows per thread for long products,
/// else the variant that pads `m` least (ties to more rows per thread).
fn matmul_variant(m: usize) -> usize {
    if m >= 256 {
        return MATMUL_TM.len() - 1;
    }
    let padded = |i: usize| m.div_ceil(16 * MATMUL_TM[i] as usize) * 16 * MATMUL_TM[i] as usize;
    (0..MATMUL_TM.len()).rev().min_by_key(|&i| padded(i)).unwrap_or(0)
}

/// A 1-D count of workgroups as a 2-D grid within the per-dimension limit.
fn grid(groups: u32, max_dim: u32) -> (u32, u32) {
    let x = groups.clamp(1, max_dim.max(1));
    (x, groups.div_ceil(x).max(1))
}

/// The most sequences one pass can take on an adapter with these limits.
pub fn pass_limit(c: &ModelConfig, l: &wgpu::Limits, requested: Option<usize>) -> Result<usize, BackendError> {
    let (k, f, t, n_in) = (c.nodes as u64, c.features() as u64, c.seq_len() as u64, c.input_n as u64);
    let widest = f.max(t).max(n_in);
    let binding = l.max_storage_buffer_binding_size.min(l.max_buffer_size);
    // Weights that must fit one binding each.
    let largest_weight = 4 * (f * f).max(k * k).max(k * f).max(t * f);
    if largest_weight > binding {
        return Err(BackendError::Device(format!(
            "a weight tensor takes {largest_weight} bytes, more than this adapter binds ({binding})"
        )));
    }
    let d = l.max_compute_workgroups_per_dimension as u64;
    let limits = [
        binding / (4 * k * widest),       // the largest activation buffer
        (u32::MAX as u64) / (k * widest), // flat u32 element indices
        16 * d / k,                       // rows / 16 workgroups (X @ W, final layer)
        MATMUL_BN as u64 * d / f,         // batch * F / 64 workgroups (A @ S)
        requested.unwrap_or(DEFAULT_MAX_BATCH_PER_PASS).max(1) as u64,
    ];
    let n = limits.iter().copied().min().unwrap_or(0);
    if n == 0 {
        return Err(BackendError::Device(format!(
            "one sequence of this model exceeds the adapter's limits (binding {binding} bytes, {d} workgroups per dimension)"
        )));
    }
    Ok(n as usize)
}

impl GpuBackend {
    /// Open a device as `opts` says and upload the model.
    pub fn new(weights: &ModelWeights, opts: &GpuOptions) -> Result<Self, BackendError> {
        let ctx = GpuContext::new(opts)?;
        Self::with_context(ctx, weights, opts)
    }

    /// Upload the model to an existing device (several models can share one). Only
    /// `opts.max_batch_per_pass` is read here; the adapter was chosen with the context.
    pub fn with_context(ctx: Arc<GpuContext>, weights: &ModelWeights, opts: &GpuOptions) -> Result<Self, BackendError> {
        let c = weights.config.clone();
        c.validate().map_err(|e| BackendError::Device(e.to_string()))?;
        let max_batch_per_pass = pass_limit(&c, &ctx.limits, opts.max_batch_per_pass)?;
        if let Some(req) = opts.max_batch_per_pass {
            if req > max_batch_per_pass {
                tracing::info!(requested = req, max_batch_per_pass, "adapter limits lower the batch per pass");
            }
        }
        let uploaded = scoped(&ctx.device, "uploading the weights", || upload_weights(&ctx, weights))??;
        tracing::debug!(max_batch_per_pass, model = %c.name, "model on the GPU");
        Ok(GpuBackend {
            ctx,
            config: c,
            max_batch_per_pass,
            wait_timeout: opts.wait_timeout,
            weights: uploaded,
            state: Mutex::new(State::default()),
        })
    }

    /// Sequences per pass: larger batches are split into several submissions.
    pub fn max_batch_per_pass(&self) -> usize {
        self.max_batch_per_pass
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Sequences the current activation buffers hold (0 before the first forward).
    pub fn buffer_capacity(&self) -> usize {
        self.state.lock().unwrap_or_else(PoisonError::into_inner).acts.as_ref().map_or(0, |a| a.capacity)
    }

    /// Make sure the buffers hold `batch` sequences: grow (to the next power of two, within
    /// the pass limit) only when a larger batch than ever before arrives.
    fn ensure_capacity(&self, st: &mut State, batch: usize) -> Result<(), BackendError> {
        if st.acts.as_ref().is_some_and(|a| a.capacity >= batch) {
            return Ok(());
        }
        let capacity = batch.next_power_of_two().min(self.max_batch_per_pass).max(batch);
        // Free the old buffers first, to lower the peak.
        st.acts = None;
        let acts = scoped(&self.ctx.device, "allocating activation buffers", || self.create_activations(capacity))?;
        tracing::debug!(capacity, "GPU activation buffers allocated");
        st.acts = Some(acts);
        Ok(())
    }

    fn create_activations(&self, capacity: usize) -> Activations {
        let c = &self.config;
        let (k, f, t, n_in) = (c.nodes as u64, c.features() as u64, c.seq_len() as u64, c.input_n as u64);
        let cap = capacity as u64;
        let device = &self.ctx.device;
        let buffer = |label: &str, floats: u64, usage: BufferUsages, mapped: bool| {
            device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size: 4 * floats, usage, mapped_at_creation: mapped })
        };
        let act = BufferUsages::STORAGE;
        let input = buffer("input", cap * k * n_in, BufferUsages::STORAGE | BufferUsages::COPY_DST, false);
        let h = buffer("h", cap * k * f, act, false);
        let s = buffer("s", cap * k * f, act, false);
        let y = buffer("y", cap * k * f, act, false);
        let out = buffer("out", cap * k * t, BufferUsages::STORAGE | BufferUsages::COPY_SRC, false);
        let upload = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("upload"),
            size: self.params_bytes() + 4 * cap * k * n_in,
            usage: BufferUsages::MAP_WRITE | BufferUsages::COPY_SRC,
            mapped_at_creation: true,
        });
        let readback = buffer("readback", cap * k * t, BufferUsages::MAP_READ | BufferUsages::COPY_DST, false);

        let w = &self.weights;
        let kern = &self.ctx.kernels;
        let params = |slot: Slot| wgpu::BufferBinding {
            buffer: &w.params,
            offset: slot.index() * w.params_stride,
            size: NonZeroU64::new(PARAMS_BYTES),
        };
        let tim_bg = bindings::TIM.bind_group(
            device,
            &kern.tim_layout,
            "tim",
            &[&input, &w.feats, &w.taps, &w.bn1_scale, &w.bn1_shift, &h],
            params(Slot::Tim),
        );
        let layer_bgs = w
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                // gc1 reads the block input h and leaves tanh(...) in y; gc2 reads y and adds
                // its tanh(...) to h (the residual).
                let second = i % 2 == 1;
                let (src, slot) = if second { (&y, Slot::MatmulAdjResidual) } else { (&h, Slot::MatmulAdjTanh) };
                let dst = if second { &h } else { &y };
                let matmul = |label: &str, storage: &[&Buffer], slot: Slot| {
                    bindings::MATMUL.bind_group(device, &kern.matmul_layout, label, storage, params(slot))
                };
                [
                    matmul("x@w", &[src, &l.weight, &s, &l.scale, &l.shift], Slot::MatmulXw),
                    matmul("a@s", &[&l.att, &s, dst, &l.scale, &l.shift], slot),
                ]
            })
            .collect();
        let final_bg = bindings::FINAL.bind_group(
            device,
            &kern.final_layout,
            "final",
            &[&h, &w.final_weight, &w.final_bias, &input, &out],
            params(Slot::Final),
        );
        Activations { capacity, input, _hidden: [h, s, y], out, upload, upload_mapped: true, readback, tim_bg, layer_bgs, final_bg }
    }

    /// Bytes of the uniform slots.
    fn params_bytes(&self) -> u64 {
        self.weights.params_stride * Slot::COUNT
    }

    /// The uniforms of every dispatch of a pass of `batch` sequences.
    fn uniforms(&self, batch: usize) -> Result<PassUniforms, BackendError> {
        let c = &self.config;
        let u = |v: usize| u32_of(v, "a kernel size");
        let (k, f, t, n_in, batch32) = (u(c.nodes)?, u(c.features())?, u(c.seq_len())?, u(c.input_n)?, u(batch)?);
        let rows = u(c.nodes * batch)?;
        let total = u(c.nodes * batch * c.features())?;
        let batch_f = u(batch * c.features())?;
        // A @ S: (nodes, nodes) x (nodes, batch * F), the BatchNorm per node and feature.
        let adj = |mode: Epilogue| MatmulParams { m: k, n: batch_f, k, lda: k, ldb: batch_f, ldc: batch_f, mode: mode as u32, feat: f };
        Ok(PassUniforms {
            tim: TimParams { batch: batch32, nodes: k, input_n: n_in, feat: f, total, ..Default::default() },
            // X @ W: (nodes * batch, F) x (F, F).
            xw: MatmulParams { m: rows, n: f, k: f, lda: f, ldb: f, ldc: f, mode: Epilogue::Store as u32, feat: f },
            adj_tanh: adj(Epilogue::BatchNormTanh),
            adj_residual: adj(Epilogue::BatchNormTanhResidual),
            final_: FinalParams { rows, seq_len: t, feat: f, batch: batch32, nodes: k, input_n: n_in, ..Default::default() },
        })
    }

    /// One submission: `batch` sequences (at most the pass limit), output appended to `out`.
    /// Three steps: write the uniforms and the input into the mapped upload buffer, encode
    /// and submit the dispatches, then read the output back (re-mapping the upload buffer for
    /// the next call on the way).
    fn pass(&self, st: &mut State, input: &[f32], batch: usize, out: &mut Vec<f32>) -> Result<(), BackendError> {
        let timeout = self.wait_timeout.unwrap_or(WAIT_BASE + WAIT_PER_SEQUENCE * batch as u32);
        self.ensure_capacity(st, batch)?;
        let uniforms = self.uniforms(batch)?;
        let in_bytes: &[u8] = bytemuck::cast_slice(input);
        self.upload(st, &uniforms, in_bytes, timeout)?;
        let out_bytes = (self.config.nodes * batch * self.config.seq_len() * 4) as u64;
        let index = self.encode(st, batch, in_bytes.len() as u64, out_bytes)?;
        self.read_back(st, index, batch, out_bytes, timeout, out)
    }

    /// The uniforms of every dispatch, then the input, into the upload buffer (mapping it
    /// first if the last pass failed before re-mapping it), and unmap it for the copy.
    fn upload(&self, st: &mut State, uniforms: &PassUniforms, in_bytes: &[u8], timeout: std::time::Duration) -> Result<(), BackendError> {
        let ctx = &*self.ctx;
        let stride = self.weights.params_stride as usize;
        let params_bytes = self.params_bytes();
        // On the stack: the stride is at most 256 (see `upload_weights`).
        let mut params = [0u8; 256 * Slot::COUNT as usize];
        let params = params
            .get_mut(..params_bytes as usize)
            .ok_or_else(|| BackendError::Device(format!("uniform alignment {} is not supported", self.weights.params_stride)))?;
        uniforms.write(stride, params);
        let upload_done = Arc::clone(&st.upload_done);
        let acts = st.acts.as_mut().ok_or_else(|| BackendError::Device("activation buffers missing".into()))?;
        if !acts.upload_mapped {
            *upload_done.lock().unwrap_or_else(PoisonError::into_inner) = None;
            let flag = Arc::clone(&upload_done);
            acts.upload.slice(..).map_async(wgpu::MapMode::Write, move |r| {
                *flag.lock().unwrap_or_else(PoisonError::into_inner) = Some(r.is_ok());
            });
            wait(ctx, None, timeout, "mapping the upload buffer")?;
            ctx.check_health()?;
            if !mapped(&ctx.device, &upload_done)? {
                return Err(BackendError::Device("could not map the upload buffer".into()));
            }
            acts.upload_mapped = true;
        }
        {
            let mut view = acts.upload.get_mapped_range_mut(..params_bytes + in_bytes.len() as u64).map_err(map_range_error)?;
            view.slice(..params.len()).copy_from_slice(params);
            view.slice(params.len()..).copy_from_slice(in_bytes);
        }
        acts.upload.unmap();
        acts.upload_mapped = false;
        Ok(())
    }

    /// Copy the uniforms and the input into place, every dispatch of the forward, and the
    /// output into the readback buffer: one command buffer, submitted.
    fn encode(&self, st: &State, batch: usize, in_len: u64, out_bytes: u64) -> Result<wgpu::SubmissionIndex, BackendError> {
        let ctx = &*self.ctx;
        let device = &ctx.device;
        let acts = st.acts.as_ref().ok_or_else(|| BackendError::Device("activation buffers missing".into()))?;
        let c = &self.config;
        let (k, f, t) = (c.nodes, c.features(), c.seq_len());
        let rows = k * batch;
        let params_bytes = self.params_bytes();
        let kern = &ctx.kernels;
        let max_dim = ctx.limits.max_compute_workgroups_per_dimension;
        let g = |v: usize| u32_of(v, "a workgroup count");
        let xw_tm = matmul_variant(rows);
        let adj_tm = matmul_variant(k);
        let xw_groups = (g(f.div_ceil(MATMUL_BN as usize))?, g(rows.div_ceil(16 * MATMUL_TM[xw_tm] as usize))?);
        let adj_groups = (g((batch * f).div_ceil(MATMUL_BN as usize))?, g(k.div_ceil(16 * MATMUL_TM[adj_tm] as usize))?);
        let (tim_x, tim_y) = grid(g((rows * f).div_ceil(TIM_WG as usize))?, max_dim);
        let fin_groups = (g(t.div_ceil(FINAL_TILE as usize))?, g(rows.div_ceil(FINAL_TILE as usize))?);

        scoped(device, "running the forward", || {
            let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("forward") });
            enc.copy_buffer_to_buffer(&acts.upload, 0, &self.weights.params, 0, params_bytes);
            enc.copy_buffer_to_buffer(&acts.upload, params_bytes, &acts.input, 0, in_len);
            {
                let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("tim-gcn"), timestamp_writes: None });
                cp.set_pipeline(&kern.tim);
                cp.set_bind_group(0, &acts.tim_bg, &[]);
                cp.dispatch_workgroups(tim_x, tim_y, 1);
                for bgs in &acts.layer_bgs {
                    cp.set_pipeline(&kern.matmul[xw_tm]);
                    cp.set_bind_group(0, &bgs[0], &[]);
                    cp.dispatch_workgroups(xw_groups.0, xw_groups.1, 1);
                    cp.set_pipeline(&kern.matmul[adj_tm]);
                    cp.set_bind_group(0, &bgs[1], &[]);
                    cp.dispatch_workgroups(adj_groups.0, adj_groups.1, 1);
                }
                cp.set_pipeline(&kern.final_);
                cp.set_bind_group(0, &acts.final_bg, &[]);
                cp.dispatch_workgroups(fin_groups.0, fin_groups.1, 1);
            }
            enc.copy_buffer_to_buffer(&acts.out, 0, &acts.readback, 0, out_bytes);
            ctx.queue.submit([enc.finish()])
        })
    }

    /// Wait for submission `index`, append its `out_bytes` of output to `out`, and map the
    /// upload buffer again for the next call (that mapping completes with this submission).
    fn read_back(
        &self,
        st: &mut State,
        index: wgpu::SubmissionIndex,
        batch: usize,
        out_bytes: u64,
        timeout: std::time::Duration,
        out: &mut Vec<f32>,
    ) -> Result<(), BackendError> {
        let ctx = &*self.ctx;
        let read_done = Arc::clone(&st.read_done);
        let upload_done = Arc::clone(&st.upload_done);
        let acts = st.acts.as_mut().ok_or_else(|| BackendError::Device("activation buffers missing".into()))?;
        *read_done.lock().unwrap_or_else(PoisonError::into_inner) = None;
        *upload_done.lock().unwrap_or_else(PoisonError::into_inner) = None;
        let flag = Arc::clone(&read_done);
        acts.readback.slice(..out_bytes).map_async(wgpu::MapMode::Read, move |r| {
            *flag.lock().unwrap_or_else(PoisonError::into_inner) = Some(r.is_ok());
        });
        let flag = Arc::clone(&upload_done);
        acts.upload.slice(..).map_async(wgpu::MapMode::Write, move |r| {
            *flag.lock().unwrap_or_else(PoisonError::into_inner) = Some(r.is_ok());
        });
        wait(ctx, Some(index), timeout, &format!("a pass of {batch} sequences"))?;
        ctx.check_health()?;
        acts.upload_mapped = mapped(&ctx.device, &upload_done)?;
        if !mapped(&ctx.device, &read_done)? {
            return Err(BackendError::Device("reading the output back failed".into()));
        }
        {
            let view = acts.readback.get_mapped_range(..out_bytes).map_err(map_range_error)?;
            match bytemuck::try_cast_slice::<u8, f32>(&view) {
                Ok(v) => out.extend_from_slice(v),
                Err(_) => out.extend(view.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))),
            }
        }
        acts.readback.unmap();
        Ok(())
    }
}

fn map_range_error(e: wgpu::MapRangeError) -> BackendError {
    BackendError::Device(format!("mapping a staging buffer: {e}"))
}

fn upload_weights(ctx: &GpuContext, w: &ModelWeights) -> Result<Weights, BackendError> {
    let c = &w.config;
    let device = &ctx.device;
    let storage = |label: &str, data: &[u8]| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents: data, usage: BufferUsages::STORAGE })
    };
    let floats = |label: &str, v: &[f32]| storage(label, bytemuck::cast_slice(v));

    // TIM: one descriptor per feature (window start, taps, tap offset, bias); the raw frames
    // are one tap of weight 1 (taps[0]).
    let n_in = c.input_n;
    let mut feats: Vec<[u32; 4]> = Vec::with_capacity(c.features());
    let mut taps: Vec<f32> = vec![1.0];
    let u = |v: usize| u32_of(v, "a TIM index");
    for i in 0..c.raw_frames {
        feats.push([u(n_in - c.raw_frames + i)?, 1, 0, 0f32.to_bits()]);
    }
    for (bank, conv) in c.banks.iter().zip(&w.tim) {
        let base = taps.len();
        taps.extend_from_slice(&conv.weight);
        for fi in 0..bank.filters {
            for p in 0..bank.positions() {
                feats.push([
                    u(n_in - bank.observed_frames + p)?,
                    u(bank.kernel_size)?,
                    u(base + fi * bank.kernel_size)?,
                    conv.bias[fi].to_bits(),
                ]);
            }
        }
    }
    debug_assert_eq!(feats.len(), c.features());
    let folded = w.folded();
    let layers = folded
        .layers
        .iter()
        .map(|l| LayerBuffers {
            weight: floats(&format!("{}.weight", l.name), l.weight),
            att: floats(&format!("{}.att", l.name), l.att),
            scale: floats(&format!("{}.scale", l.name), &l.affine.scale),
            shift: floats(&format!("{}.shift", l.name), &l.affine.shift),
        })
        .collect();
    // 256 is the largest alignment WebGPU allows an adapter to ask for.
    let params_stride = (ctx.limits.min_uniform_buffer_offset_alignment as u64).max(PARAMS_BYTES).max(256);
    let params = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("params"),
        size: params_stride * Slot::COUNT,
        usage: BufferUsages::UNIFORM | BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    Ok(Weights {
        feats: storage("tim.feats", bytemuck::cast_slice(&feats)),
        taps: floats("tim.taps", &taps),
        bn1_scale: floats(&format!("{}.scale", input_norm()), &folded.bn1.scale),
        bn1_shift: floats(&format!("{}.shift", input_norm()), &folded.bn1.shift),
        layers,
        final_weight: floats("final.weight", &w.final_weight),
        final_bias: floats("final.bias", &w.final_bias),
        params,
        params_stride,
    })
}

impl Backend for GpuBackend {
    fn kind(&self) -> crate::backend::RunningKind {
        crate::backend::RunningKind::Gpu
    }

    fn device_name(&self) -> String {
        self.ctx.describe()
    }

    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn forward_batch(&self, input: &[f32], batch: usize) -> Result<Vec<f32>, BackendError> {
        self.ctx.check_health()?;
        let c = &self.config;
        let per_in = c.nodes * c.input_n;
        let mut out = Vec::with_capacity(batch * c.nodes * c.seq_len());
        let mut st = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let mut start = 0;
        while start < batch {
            let n = (batch - start).min(self.max_batch_per_pass);
            if let Err(e) = self.pass(&mut st, &input[start * per_in..(start + n) * per_in], n, &mut out) {
                // Do not trust half-used buffers: the next call starts afresh.
                st.acts = None;
                return Err(e);
            }
            start += n;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_variant_pads_least() {
        assert_eq!(MATMUL_TM[matmul_variant(66)], 1);
        assert_eq!(MATMUL_TM[matmul_variant(64)], 4);
        assert_eq!(MATMUL_TM[matmul_variant(32)], 2);
        assert_eq!(MATMUL_TM[matmul_variant(66 * 17)], 4);
    }

    #[test]
    fn grid_stays_within_limits() {
        assert_eq!(grid(10, 65535), (10, 1));
        assert_eq!(grid(65536, 65535), (65535, 2));
        assert_eq!(grid(0, 65535), (1, 1));
    }

    #[test]
    fn pass_limit_follows_adapter_limits() {
        let c = ModelConfig::paper(10, 25);
        let l = wgpu::Limits::default();
        // 128 MiB bindings: 134217728 / (4 * 66 * 223) = 2279 sequences.
        assert_eq!(pass_limit(&c, &l, Some(100_000)).unwrap(), 2279);
        assert_eq!(pass_limit(&c, &l, None).unwrap(), 2279);
        assert_eq!(pass_limit(&c, &l, Some(7)).unwrap(), 7);
        let big = wgpu::Limits { max_storage_buffer_binding_size: 1 << 40, max_buffer_size: 1 << 40, ..l.clone() };
        assert_eq!(pass_limit(&c, &big, None).unwrap(), DEFAULT_MAX_BATCH_PER_PASS);
        let few = wgpu::Limits { max_compute_workgroups_per_dimension: 100, ..big };
        assert_eq!(pass_limit(&c, &few, None).unwrap(), 16 * 100 / 66);
        let tiny = wgpu::Limits { max_storage_buffer_binding_size: 1024, ..l };
        assert!(matches!(pass_limit(&c, &tiny, None), Err(BackendError::Device(_))));
    }
}
