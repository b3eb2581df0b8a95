//! Criterion benchmarks of the CPU forward (the paper's 10 -> 25 model, seeded random
//! weights) at batch 1, 16, 64 and 256: `cargo bench --bench forward`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use posecast::backend::Backend;
use posecast::config::ModelConfig;
use posecast::{CpuBackend, ModelWeights};

fn forward(c: &mut Criterion) {
    let config = ModelConfig::paper(10, 25);
    let cpu = CpuBackend::new(&ModelWeights::random(&config, 1));
    let mut group = c.benchmark_group("cpu_forward");
    for batch in [1usize, 16, 64, 256] {
        let input: Vec<f32> = (0..batch * config.nodes * config.input_n).map(|i| ((i % 97) as f32 - 48.0) * 10.0).collect();
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_with_input(BenchmarkId::from_parameter(batch), &batch, |b, &batch| {
            b.iter(|| cpu.forward(&input, batch).expect("forward"))
        });
    }
    group.finish();
}

criterion_group!(benches, forward);
criterion_main!(benches);
