//! `posecast bench`: forecasts per second and latency percentiles of a backend, per batch size.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::backend::{Backend, BackendKind};
use crate::config::ModelConfig;
use crate::weights::ModelWeights;

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Weight file. Without it: seeded random weights of the paper's 10 -> 25 frame model.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: BackendKind,
    /// GPU adapter to use, by a substring of its name.
    #[arg(long)]
    pub adapter: Option<String>,
    /// Batch sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64,256")]
    pub batch: Vec<usize>,
    /// Measured seconds per batch size (after a warm-up).
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Print `{"backend", "adapter", "results": [...]}` as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub p50: f64,
    pub p99: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BatchResult {
    pub batch: usize,
    pub forecasts_per_s: f64,
    pub latency_ms: Latency,
    #[serde(skip)]
    pub calls: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub backend: String,
    pub adapter: String,
    pub results: Vec<BatchResult>,
}

/// Nearest-rank percentile of sorted samples.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Deterministic inputs in mm-like magnitudes.
fn bench_input(n: usize) -> Vec<f32> {
    let mut mt = rand_mt::Mt::new(7);
    (0..n).map(|_| (mt.next_u32() as f32 / u32::MAX as f32 - 0.5) * 1000.0).collect()
}

/// Time `model` at one batch size: warm up (at least one call, about a fifth of the budget up
/// to half a second), then call it until `seconds` have passed (at least once).
pub fn bench_batch(model: &dyn Backend, batch: usize, seconds: f64) -> Result<BatchResult> {
    let c = model.config();
    let input = bench_input(batch * c.nodes * c.input_n);
    let warm = Duration::from_secs_f64((seconds / 5.0).min(0.5));
    let start = Instant::now();
    loop {
        model.forward(&input, batch).with_context(|| format!("forward of batch {batch}"))?;
        if start.elapsed() >= warm {
            break;
        }
    }
    let budget = Duration::from_secs_f64(seconds);
    let mut samples = Vec::new();
    let start = Instant::now();
    loop {
        let t = Instant::now();
        model.forward(&input, batch).with_context(|| format!("forward of batch {batch}"))?;
        samples.push(t.elapsed().as_secs_f64() * 1e3);
        if start.elapsed() >= budget {
            break;
        }
    }
    let total = start.elapsed().as_secs_f64();
    samples.sort_by(f64::total_cmp);
    Ok(BatchResult {
        batch,
        forecasts_per_s: (batch * samples.len()) as f64 / total,
        latency_ms: Latency { p50: percentile(&samples, 0.50), p99: percentile(&samples, 0.99) },
        calls: samples.len(),
    })
}

pub fn run(args: &BenchArgs) -> Result<()> {
    if args.batch.is_empty() || args.batch.contains(&0) {
        bail!("--batch needs positive sizes, e.g. 1,16,64,256");
    }
    if !(args.seconds > 0.0 && args.seconds.is_finite()) {
        bail!("--seconds must be positive");
    }
    let (weights, source) = match &args.weights {
        Some(p) => (ModelWeights::load(p).with_context(|| format!("loading {}", p.display()))?, p.display().to_string()),
        None => (ModelWeights::random(&ModelConfig::paper(10, 25), 1), "random weights (seed 1), no --weights given".to_string()),
    };
    let model = crate::backend::open(&weights, args.backend, args.adapter.as_deref())?;
    if args.weights.is_none() {
        tracing::warn!("benchmarking seeded random weights of the paper's model (no --weights given)");
    }
    let mut results = Vec::with_capacity(args.batch.len());
    for &b in &args.batch {
        let r = bench_batch(model.as_ref(), b, args.seconds)?;
        tracing::debug!(batch = b, calls = r.calls, "measured");
        results.push(r);
    }
    let report = BenchReport { backend: model.kind().to_string(), adapter: model.device_name(), results };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let c = model.config();
        println!("backend {}, device {}", report.backend, report.adapter);
        println!(
            "model {} ({:.3} GFLOP per forecast), {source}, {} s per batch size",
            c.name,
            c.flops_per_forecast() / 1e9,
            args.seconds
        );
        println!("{:>7} {:>13} {:>10} {:>10} {:>7}", "batch", "forecasts/s", "p50 ms", "p99 ms", "calls");
        for r in &report.results {
            println!(
                "{:>7} {:>13.1} {:>10.2} {:>10.2} {:>7}",
                r.batch, r.forecasts_per_s, r.latency_ms.p50, r.latency_ms.p99, r.calls
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&[3.0], 0.99), 3.0);
        assert!(percentile(&[], 0.5).is_nan());
    }

    #[test]
    fn json_has_the_documented_shape() {
        let r = BenchReport {
            backend: "gpu".into(),
            adapter: "x".into(),
            results: vec![BatchResult { batch: 1, forecasts_per_s: 2.0, latency_ms: Latency { p50: 1.0, p99: 2.0 }, calls: 3 }],
        };
        let s = serde_json::to_string(&r).unwrap();
        assert_eq!(
            s,
            r#"{"backend":"gpu","adapter":"x","results":[{"batch":1,"forecasts_per_s":2.0,"latency_ms":{"p50":1.0,"p99":2.0}}]}"#
        );
    }

    #[test]
    fn cpu_bench_runs() {
        let mut c = ModelConfig::paper(10, 10);
        c.blocks = 1;
        let w = ModelWeights::random(&c, 3);
        let cpu = crate::cpu::CpuBackend::new(&w);
        let r = bench_batch(&cpu, 2, 0.01).unwrap();
        assert_eq!(r.batch, 2);
        assert!(r.calls >= 1 && r.forecasts_per_s > 0.0 && r.latency_ms.p99 >= r.latency_ms.p50);
    }
}
