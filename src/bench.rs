//! `posecast bench`: forecasts per second and latency percentiles of a backend, per batch size
//! ([`bench_batch`]), or one request timed phase by phase ([`bench_request`]); the command's
//! flags and output are the binary's (`src/cli/bench.rs`). [`percentile`] is the one
//! nearest-rank percentile of every measuring command (`bench`, `bench-http`, `bench-stream`).

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::Serialize;

use crate::backend::{Backend, RunningKind};
use crate::pose::root::RootForecast;

/// Medians (ms) of each phase of a request, over `calls` runs.
#[derive(Debug, Clone, Serialize)]
pub struct RequestPhases {
    pub calls: usize,
    pub sequences: usize,
    pub parse_json_ms: f64,
    pub prepare_ms: f64,
    pub forward_ms: f64,
    pub response_ms: f64,
    pub serialise_ms: f64,
    pub total_ms: f64,
    /// (prepare + response) / forward: what the request's geometry costs beside the model.
    pub geometry_share_of_forward: f64,
}

/// Time a request body end to end on `model` for about `seconds` (after a short warm-up), its
/// world-frame sequences' root forecast by `root`, as the server's `--root-forecast` chooses it.
pub fn bench_request(model: &dyn Backend, body: &[u8], seconds: f64, root: &RootForecast) -> Result<RequestPhases> {
    use crate::forecast::{prepare_with, ForecastRequest};
    let c = model.config();
    let once = || -> Result<[f64; 6]> {
        let t0 = Instant::now();
        let req: ForecastRequest = serde_json::from_slice(body).context("the request is not a forecast request")?;
        let t1 = Instant::now();
        let p = prepare_with(req, c, usize::MAX, root)?;
        let t2 = Instant::now();
        let out = model.forward(&p.batch_input(), p.sequences.len())?;
        let t3 = Instant::now();
        let outputs: Vec<&[f32]> = out.chunks(c.nodes * c.seq_len()).collect();
        let r = p.response(c, &outputs)?;
        let t4 = Instant::now();
        let json = serde_json::to_vec(&r)?;
        let t5 = Instant::now();
        std::hint::black_box(json);
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok([ms(t0, t1), ms(t1, t2), ms(t2, t3), ms(t3, t4), ms(t4, t5), p.sequences.len() as f64])
    };
    let warm = Instant::now();
    while warm.elapsed().as_secs_f64() < (seconds / 5.0).min(0.5) {
        once()?;
    }
    let mut runs = Vec::new();
    let start = Instant::now();
    while runs.is_empty() || start.elapsed().as_secs_f64() < seconds {
        runs.push(once()?);
    }
    let median = |i: usize| {
        let mut v: Vec<f64> = runs.iter().map(|r| r[i]).collect();
        v.sort_by(f64::total_cmp);
        percentile(&v, 0.5)
    };
    let mut totals: Vec<f64> = runs.iter().map(|r| r[..5].iter().sum()).collect();
    totals.sort_by(f64::total_cmp);
    let (prepare_ms, forward_ms, response_ms) = (median(1), median(2), median(3));
    Ok(RequestPhases {
        calls: runs.len(),
        sequences: runs[0][5] as usize,
        parse_json_ms: median(0),
        prepare_ms,
        forward_ms,
        response_ms,
        serialise_ms: median(4),
        total_ms: percentile(&totals, 0.5),
        geometry_share_of_forward: (prepare_ms + response_ms) / forward_ms,
    })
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
    pub backend: RunningKind,
    pub adapter: String,
    pub results: Vec<BatchResult>,
}

/// The `q` quantile (0 to 1) of ascending samples, nearest rank: the smallest sample with at
/// least a fraction `q` of them at or below it (`q` = 0 gives the first, 1 the last).
///
/// No samples give 0: a load level in which no request succeeded reports zero latencies beside
/// its error count, and the JSON reports stay numbers (serde_json writes NaN as `null`).
/// `posecast bench` always has samples.
pub fn percentile<T: Copy + Into<f64>>(sorted: &[T], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1].into()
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::weights::ModelWeights;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&v, 1.0), 100.0);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&[3.0], 0.99), 3.0);
        assert_eq!(percentile::<f64>(&[], 0.5), 0.0);
        let micros: Vec<u32> = (1..=100).map(|x| x * 1000).collect();
        assert_eq!(percentile(&micros, 0.9), 90_000.0);
    }

    #[test]
    fn json_has_the_documented_shape() {
        let r = BenchReport {
            backend: RunningKind::Gpu,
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
