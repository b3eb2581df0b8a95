//! `posecast bench`: forecasts per second and latency percentiles of a backend per batch size,
//! or one request timed phase by phase ([`posecast::bench`] measures; this checks the flags,
//! loads the model and prints).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use posecast::backend::BackendKind;
use posecast::bench::{bench_batch, bench_request, BenchReport};
use posecast::config::ModelConfig;
use posecast::weights::ModelWeights;

use super::root_forecast::RootForecastArg;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Weight file. Without it: seeded random weights of the paper's 10 -> 25 frame model.
    #[arg(long)]
    weights: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendKind,
    /// GPU adapter to use, by a substring of its name.
    #[arg(long)]
    adapter: Option<String>,
    /// Batch sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64,256")]
    batch: Vec<usize>,
    /// Measured seconds per batch size (after a warm-up).
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Print `{"backend", "adapter", "results": [...]}` as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Time one request end to end instead (a `POST /predict` body): JSON parsing, the
    /// request's geometry (resampling, canonicalisation, retargeting), the forward, the
    /// response's geometry (bones, root, clock) and serialising, each phase's median.
    #[arg(long, value_name = "FILE")]
    request: Option<PathBuf>,
    /// With `--request`: the root forecast of its world-frame sequences, as `serve` takes it.
    #[command(flatten)]
    root_forecast: RootForecastArg,
}

/// The log target these lines have always had (they were the library's before the flags moved
/// here), so that log filters and readers see the same lines.
const LOG_TARGET: &str = "posecast::bench";

pub fn run(args: BenchArgs) -> Result<()> {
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
    let model = posecast::backend::open(&weights, args.backend, args.adapter.as_deref())?;
    if args.weights.is_none() {
        tracing::warn!(target: LOG_TARGET, "benchmarking seeded random weights of the paper's model (no --weights given)");
    }
    if let Some(path) = &args.request {
        let body = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let r = bench_request(model.as_ref(), &body, args.seconds, &args.root_forecast.load()?)?;
        if args.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!("backend {}, device {}, model {}", model.kind(), model.device_name(), model.config().name);
            println!("request {} ({} sequences), {} calls, medians:", path.display(), r.sequences, r.calls);
            println!("  parse JSON   {:>9.4} ms", r.parse_json_ms);
            println!("  prepare      {:>9.4} ms  (fill, axes, resample, canonicalise, retarget)", r.prepare_ms);
            println!("  forward      {:>9.4} ms", r.forward_ms);
            println!("  response     {:>9.4} ms  (bones back, root forecast, output clock, axes)", r.response_ms);
            println!("  serialise    {:>9.4} ms", r.serialise_ms);
            println!("  total        {:>9.4} ms", r.total_ms);
            println!("  prepare + response = {:.1}% of the forward", 100.0 * r.geometry_share_of_forward);
        }
        return Ok(());
    }
    let mut results = Vec::with_capacity(args.batch.len());
    for &b in &args.batch {
        let r = bench_batch(model.as_ref(), b, args.seconds)?;
        tracing::debug!(target: LOG_TARGET, batch = b, calls = r.calls, "measured");
        results.push(r);
    }
    let report = BenchReport { backend: model.kind(), adapter: model.device_name(), results };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let c = model.config();
        println!("backend {}, device {}", report.backend, report.adapter);
        println!("model {} ({:.3} GFLOP per forecast), {source}, {} s per batch size", c.name, c.flops_per_forecast() / 1e9, args.seconds);
        println!("{:>7} {:>13} {:>10} {:>10} {:>7}", "batch", "forecasts/s", "p50 ms", "p99 ms", "calls");
        for r in &report.results {
            println!("{:>7} {:>13.1} {:>10.2} {:>10.2} {:>7}", r.batch, r.forecasts_per_s, r.latency_ms.p50, r.latency_ms.p99, r.calls);
        }
    }
    Ok(())
}
