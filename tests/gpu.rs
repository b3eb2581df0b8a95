//! The GPU backend against the CPU backend (and the reference vectors). Every test that needs
//! an adapter skips with a visible `SKIPPED:` line when the machine has no adapter at all; a
//! software one (llvmpipe from mesa-vulkan-drivers) counts, so CI runs them. With
//! `POSECAST_REQUIRE_GPU=1` a missing adapter fails the tests instead.

mod common;

use std::sync::{Arc, OnceLock};

use common::{max_abs_diff, random_input, shared, tensor};
use posecast::backend::{Backend, BackendError, BackendKind, RunningKind};
use posecast::config::TimBank;
use posecast::data::Protocol;
use posecast::gpu::{adapter, GpuBackend, GpuContext, GpuOptions};
use posecast::{eval, CpuBackend, ModelConfig, ModelWeights};

/// Max abs difference allowed against the CPU path, in mm.
const TOL_MM: f32 = 0.01;

/// Software adapters allowed, and a wait far past the default: these tests check numbers, not
/// the guard against a hung device (`a_pass_that_outlives_its_wait_is_device_lost_not_a_hang`
/// does), and llvmpipe on a loaded two-core machine can need many times its idle 0.25 s a
/// sequence, past the default's 30 s + 1 s a sequence.
fn options() -> GpuOptions {
    GpuOptions { allow_software: true, wait_timeout: Some(std::time::Duration::from_secs(900)), ..GpuOptions::default() }
}

/// One device shared by the tests (opening it and compiling the kernels is the slow part on
/// llvmpipe). `None`, with a visible message, only when there is no adapter at all.
fn context() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Option<Arc<GpuContext>>> = OnceLock::new();
    let ctx = CTX
        .get_or_init(|| {
            let adapters = adapter::available();
            if adapters.is_empty() {
                // CI sets this so that a runner without llvmpipe fails instead of skipping.
                if std::env::var_os("POSECAST_REQUIRE_GPU").is_some_and(|v| v != "0") {
                    panic!("POSECAST_REQUIRE_GPU is set but no GPU adapter exists");
                }
                return None;
            }
            let ctx = GpuContext::new(&options()).expect("an adapter exists, so the GPU backend must open");
            eprintln!("GPU tests on {}", ctx.describe());
            Some(ctx)
        })
        .clone();
    if ctx.is_none() {
        posecast::test_skips::record("no GPU adapter (not even llvmpipe: apt-get install mesa-vulkan-drivers libvulkan1)");
    }
    ctx
}

fn gpu_with(w: &ModelWeights, max_batch_per_pass: Option<usize>) -> Option<GpuBackend> {
    let ctx = context()?;
    let opts = GpuOptions { max_batch_per_pass, ..options() };
    Some(GpuBackend::with_context(ctx, w, &opts).expect("model uploads"))
}

fn gpu(w: &ModelWeights) -> Option<GpuBackend> {
    gpu_with(w, None)
}

/// GPU and CPU forwards of the same random input; returns the max abs difference.
fn compare(w: &ModelWeights, g: &GpuBackend, batch: usize, seed: u32) -> f32 {
    let c = &w.config;
    let input = random_input(batch * c.nodes * c.input_n, seed);
    let want = CpuBackend::new(w).forward(&input, batch).unwrap();
    let got = g.forward(&input, batch).unwrap();
    assert_eq!(got.len(), batch * c.nodes * c.seq_len());
    let err = max_abs_diff(&got, &want);
    eprintln!("{} batch {batch}: max |gpu - cpu| = {err:.2e} mm", c.name);
    err
}

fn small_paper(blocks: usize) -> ModelConfig {
    let mut c = ModelConfig::paper(10, 25);
    c.blocks = blocks;
    c
}

#[test]
fn batch_1_matches_cpu() {
    let w = ModelWeights::random(&ModelConfig::paper(10, 25), 1);
    let Some(g) = gpu(&w) else { return };
    let err = compare(&w, &g, 1, 11);
    assert!(err < TOL_MM, "batch 1: GPU differs from CPU by {err} mm");
}

#[test]
fn odd_batches_match_cpu_and_buffers_are_reused() {
    let w = ModelWeights::random(&small_paper(4), 2);
    let Some(g) = gpu(&w) else { return };
    assert_eq!(g.buffer_capacity(), 0);
    // Growing, then smaller batches on the same (reused) buffers: capacity only grows, to the
    // next power of two.
    for (batch, seed, capacity) in [(3, 21, 4), (17, 22, 32), (5, 23, 32), (3, 24, 32)] {
        let err = compare(&w, &g, batch, seed);
        assert!(err < TOL_MM, "batch {batch}: GPU differs from CPU by {err} mm");
        assert_eq!(g.buffer_capacity(), capacity, "after batch {batch}");
    }
}

#[test]
fn large_batch_matches_cpu() {
    // One block keeps this quick on llvmpipe; the size is what is tested (many workgroups in
    // both matmul shapes, buffers past the first growth).
    let w = ModelWeights::random(&small_paper(1), 3);
    let Some(g) = gpu(&w) else { return };
    let err = compare(&w, &g, 300, 31);
    assert!(err < TOL_MM, "batch 300: GPU differs from CPU by {err} mm");
}

#[test]
fn hidden_layers_match_cpu_tightly() {
    // Outputs of about +-500 mm round at 3e-5 mm, which could hide small errors in the graph
    // convolutions. With +-5 mm inputs rounding is at 5e-7 mm, so this catches, e.g., a
    // residual scaled by 0.999 (about 1e-3 mm here).
    let w = ModelWeights::random(&ModelConfig::paper(10, 25), 12);
    let Some(g) = gpu(&w) else { return };
    let c = &w.config;
    let batch = 2;
    let input: Vec<f32> = random_input(batch * c.nodes * c.input_n, 120).iter().map(|v| v * 0.01).collect();
    let want = CpuBackend::new(&w).forward(&input, batch).unwrap();
    let got = g.forward(&input, batch).unwrap();
    let err = max_abs_diff(&got, &want);
    eprintln!("small inputs: max |gpu - cpu| = {err:.2e} mm");
    assert!(err < 1e-4, "GPU differs from CPU by {err} mm on small inputs");
}

#[test]
fn other_configs_match_cpu() {
    // 10 -> 10 frames with 2 blocks.
    let mut c1 = ModelConfig::paper(10, 10);
    c1.blocks = 2;
    // 12 observed frames, an extra TIM bank, 3 blocks, 45 nodes: every size off the paper's.
    let mut c2 = ModelConfig::paper(12, 7);
    c2.blocks = 3;
    c2.nodes = 45;
    c2.banks.push(TimBank { observed_frames: 12, filters: 5, kernel_size: 4 });
    c2.validate().unwrap();
    assert_ne!(c2.features(), 223);
    for (c, seed) in [(c1, 41), (c2, 42)] {
        let w = ModelWeights::random(&c, seed);
        let Some(g) = gpu(&w) else { return };
        for batch in [1, 6] {
            let err = compare(&w, &g, batch, seed + batch as u32);
            assert!(err < TOL_MM, "{} (F = {}) batch {batch}: GPU differs from CPU by {err} mm", c.name, c.features());
        }
    }
}

#[test]
fn split_batches_give_the_same_result() {
    let w = ModelWeights::random(&small_paper(2), 5);
    let Some(whole) = gpu(&w) else { return };
    let split = gpu_with(&w, Some(4)).unwrap();
    assert_eq!(split.max_batch_per_pass(), 4);
    let c = &w.config;
    let input = random_input(17 * c.nodes * c.input_n, 51);
    let a = whole.forward(&input, 17).unwrap();
    let b = split.forward(&input, 17).unwrap();
    let err = max_abs_diff(&a, &b);
    assert!(err <= 1e-4, "split into passes of 4: differs by {err} mm");
    assert_eq!(split.buffer_capacity(), 4, "passes never allocate past the limit");
    let cpu = CpuBackend::new(&w).forward(&input, 17).unwrap();
    assert!(max_abs_diff(&b, &cpu) < TOL_MM);
}

#[test]
fn bad_input_and_empty_batch() {
    let w = ModelWeights::random(&small_paper(1), 6);
    let Some(g) = gpu(&w) else { return };
    assert!(matches!(g.forward(&[0.0; 5], 1), Err(BackendError::InputShape { .. })));
    assert!(g.forward(&[], 0).unwrap().is_empty());
}

#[test]
fn concurrent_callers_get_their_own_results() {
    let w = ModelWeights::random(&small_paper(1), 7);
    let Some(g) = gpu(&w) else { return };
    let g = Arc::new(g);
    let cpu = Arc::new(CpuBackend::new(&w));
    let handles: Vec<_> = (0..3)
        .map(|i| {
            let (g, cpu) = (Arc::clone(&g), Arc::clone(&cpu));
            std::thread::spawn(move || {
                let c = g.config().clone();
                let batch = 2 + i;
                let input = random_input(batch * c.nodes * c.input_n, 70 + i as u32);
                let err = max_abs_diff(&g.forward(&input, batch).unwrap(), &cpu.forward(&input, batch).unwrap());
                assert!(err < TOL_MM, "thread {i}: {err} mm");
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap();
    }
}

#[test]
fn bad_adapter_name_is_no_adapter() {
    // Needs no adapter: with none, or none matching, the answer is the same error.
    let w = ModelWeights::random(&small_paper(1), 8);
    let opts = GpuOptions { adapter: Some("no-such-adapter-xyz".into()), ..options() };
    match GpuBackend::new(&w, &opts) {
        Err(BackendError::NoAdapter(msg)) => assert!(msg.contains("no-such-adapter-xyz") || msg.contains("no Vulkan"), "{msg}"),
        Err(e) => panic!("expected NoAdapter, got {e}"),
        Ok(_) => panic!("expected NoAdapter, got a backend"),
    }
    match posecast::backend::open(&w, BackendKind::Gpu, Some("no-such-adapter-xyz")) {
        Err(BackendError::NoAdapter(_)) => {}
        Err(e) => panic!("expected NoAdapter, got {e}"),
        Ok(_) => panic!("expected NoAdapter, got a backend"),
    }
    // Auto never fails for want of a GPU: it falls back to the CPU.
    let auto = posecast::backend::open(&w, BackendKind::Auto, Some("no-such-adapter-xyz")).unwrap();
    assert_eq!(auto.kind(), RunningKind::Cpu);
}

#[test]
fn open_gpu_picks_an_adapter_by_name() {
    let Some(ctx) = context() else { return };
    let w = ModelWeights::random(&small_paper(1), 9);
    // The first word of the shared adapter's name, in upper case: matching ignores case.
    let word = ctx.adapter_info().name.split_whitespace().next().unwrap_or("").to_uppercase();
    let g = posecast::backend::open(&w, BackendKind::Gpu, Some(&word)).unwrap();
    assert_eq!(g.kind(), RunningKind::Gpu);
    assert!(g.device_name().to_uppercase().contains(&word), "{} vs {word}", g.device_name());
    assert!(g.device_name().contains(&format!("{:?}", ctx.adapter_info().backend)));
}

#[test]
fn device_lost_is_reported_not_hung() {
    if context().is_none() {
        return;
    }
    // A context of its own, since this one is marked lost.
    let ctx = GpuContext::new(&options()).unwrap();
    let w = ModelWeights::random(&small_paper(1), 10);
    let g = GpuBackend::with_context(Arc::clone(&ctx), &w, &options()).unwrap();
    let c = w.config.clone();
    let input = random_input(c.nodes * c.input_n, 100);
    g.forward(&input, 1).unwrap();
    ctx.simulate_device_lost("test");
    assert!(matches!(g.forward(&input, 1), Err(BackendError::DeviceLost(_))));
}

#[test]
fn a_pass_that_outlives_its_wait_is_device_lost_not_a_hang() {
    if context().is_none() {
        return;
    }
    // A context of its own, since this one ends up lost. No device finishes an 8-sequence
    // pass of the full model in a microsecond, so the wait runs out, as it would on a hang.
    // (Small, because the abandoned pass still runs to its end beside the other tests.)
    let ctx = GpuContext::new(&options()).unwrap();
    let w = ModelWeights::random(&ModelConfig::paper(10, 25), 11);
    let opts = GpuOptions { wait_timeout: Some(std::time::Duration::from_micros(1)), ..options() };
    let g = GpuBackend::with_context(Arc::clone(&ctx), &w, &opts).unwrap();
    let input = random_input(8 * w.config.nodes * w.config.input_n, 101);
    match g.forward(&input, 8) {
        Err(BackendError::DeviceLost(why)) => assert!(why.contains("did not finish"), "{why}"),
        other => panic!("expected DeviceLost, got {:?}", other.map(|v| v.len())),
    }
    // And it stays lost: nothing on that device is trusted again.
    assert!(matches!(g.forward(&input[..w.config.nodes * w.config.input_n], 1), Err(BackendError::DeviceLost(_))));
}

fn check_io(model_file: &str, io_file: &str) {
    let Some(sh) = shared() else { return };
    let weights = ModelWeights::load(&sh.join("testvectors").join(model_file)).unwrap();
    let Some(g) = gpu(&weights) else { return };
    let io = sh.join("testvectors").join(io_file);
    let (shape, input) = tensor(&io, "input");
    let (_, output) = tensor(&io, "output");
    let batch = shape[0];
    let ours = g.forward(&input, batch).unwrap();
    let err = max_abs_diff(&ours, &output);
    assert!(err < TOL_MM, "GPU forward differs from the reference by {err} mm");
}

#[test]
fn reference_vectors_seed1_in10_out25() {
    check_io("model_seed1_in10_out25.safetensors", "io_seed1_in10_out25_walking.safetensors");
}

#[test]
fn reference_vectors_seed2_in10_out10() {
    check_io("model_seed2_in10_out10.safetensors", "io_seed2_in10_out10_eating.safetensors");
}

#[test]
fn eval_table_matches_cpu() {
    let Some(sh) = shared() else { return };
    let weights = ModelWeights::load(&sh.join("testvectors/model_seed1_in10_out25.safetensors")).unwrap();
    let Some(g) = gpu(&weights) else { return };
    let data = sh.join("data/h36m");
    let cpu = eval::evaluate(&CpuBackend::new(&weights), &data, Protocol::Standard, &["walking"]).unwrap();
    let ours = eval::evaluate(&g, &data, Protocol::Standard, &["walking"]).unwrap();
    assert_eq!(cpu.horizons_ms, ours.horizons_ms);
    let (a, b) = (cpu.action("walking").unwrap(), ours.action("walking").unwrap());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < TOL_MM as f64, "MPJPE CPU {a:?} vs GPU {b:?}");
    }
}

/// A random but valid model shape from `seed`: nodes, horizons, TIM banks and depth all vary,
/// so no size the fast paths special-case (the paper's 66 x 223) hides a wrong index.
fn random_config(seed: u32) -> ModelConfig {
    let mut mt = rand_mt::Mt::new(seed);
    let mut pick = |lo: usize, hi: usize| lo + (mt.next_u32() as usize) % (hi - lo + 1);
    let input_n = pick(3, 12);
    let banks = (0..pick(1, 3))
        .map(|_| {
            let observed_frames = pick(1, input_n);
            TimBank { observed_frames, filters: pick(1, 6), kernel_size: pick(1, observed_frames) }
        })
        .collect();
    let c = ModelConfig {
        name: format!("random-{seed}"),
        input_n,
        output_n: pick(1, 25),
        nodes: pick(1, 70),
        raw_frames: pick(0, input_n),
        banks,
        blocks: pick(1, 3),
        fps: 25,
        bn_eps: 1e-5,
        skeleton: &posecast::data::skeleton::H36M,
    };
    c.validate().unwrap_or_else(|e| panic!("seed {seed}: {e}"));
    c
}

/// `common::naive_forward` (the model element by element in f64, from MODEL.md) is the oracle:
/// both fast backends match it on random shapes, weights, inputs and batch sizes.
#[test]
fn cpu_and_gpu_match_the_naive_oracle_on_random_models() {
    let ctx = context();
    let mut gpu_checked = 0;
    for seed in 0..12u32 {
        let c = random_config(seed);
        let w = ModelWeights::random(&c, 1000 + seed);
        let cpu = CpuBackend::new(&w);
        let gpu = ctx.as_ref().map(|ctx| GpuBackend::with_context(ctx.clone(), &w, &options()).expect("model uploads"));
        for batch in [1usize, 2, 7, 33] {
            let input = random_input(batch * c.nodes * c.input_n, seed * 100 + batch as u32);
            let want = common::naive_forward(&w, &input, batch);
            let what = format!("seed {seed} batch {batch} {c:?}");
            let got = cpu.forward(&input, batch).unwrap();
            let e = max_abs_diff(&got, &want);
            assert!(e < TOL_MM, "cpu vs oracle {e} mm: {what}");
            if let Some(g) = &gpu {
                let got = g.forward(&input, batch).unwrap();
                let e = max_abs_diff(&got, &want);
                assert!(e < TOL_MM, "gpu vs oracle {e} mm: {what}");
                gpu_checked += 1;
            }
        }
    }
    // No adapter: the CPU half ran; `context()` has recorded the skip (or failed under
    // POSECAST_REQUIRE_GPU).
    assert!(ctx.is_none() || gpu_checked == 48);
}
