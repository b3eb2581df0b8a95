//! The raw CPU forward, without the server: the baseline `posecast bench-http` is compared to.
//!
//! `cargo run --release --example raw_forward -- [BATCHES] [SECONDS]`, e.g. `1,64 3`: per batch
//! size, the median forward latency and forecasts per second, random weights of the paper's
//! 10-25 model.

use std::time::{Duration, Instant};

use posecast::{Backend, CpuBackend, ModelConfig, ModelWeights};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let batches: Vec<usize> = args.next().unwrap_or_else(|| "1,64".into()).split(',').map(str::parse).collect::<Result<_, _>>()?;
    let seconds: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3.0);
    let config = ModelConfig::paper(10, 25);
    let backend = CpuBackend::new(&ModelWeights::random(&config, 1));
    println!("{:>6} {:>12} {:>12} {:>13}", "batch", "median ms", "mean ms", "forecasts/s");
    for &b in &batches {
        let input: Vec<f32> = (0..b * config.nodes * config.input_n).map(|i| ((i * 7919) % 1000) as f32 - 500.0).collect();
        backend.forward(&input, b)?;
        let mut times = Vec::new();
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs_f64(seconds) || times.len() < 3 {
            let t = Instant::now();
            backend.forward(&input, b)?;
            times.push(t.elapsed().as_secs_f64());
        }
        let total: f64 = times.iter().sum();
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        println!("{b:>6} {:>12.3} {:>12.3} {:>13.1}", median * 1e3, total / times.len() as f64 * 1e3, (b * times.len()) as f64 / total);
    }
    Ok(())
}
