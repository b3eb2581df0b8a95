//! `posecast bench-stream`: the flags of [`posecast::client::bench_stream`], which checks them
//! ([`StreamBenchOptions::validate`]).

use anyhow::Result;
use posecast::client::bench_stream::{self, StreamBenchOptions, StreamBenchReport};

use super::load::{run_and_print, LoadClientArgs};

#[derive(clap::Args)]
pub struct BenchStreamArgs {
    /// The streaming endpoint of a running server (loopback only), ws://127.0.0.1:PORT/v1/stream.
    #[arg(long)]
    url: String,
    /// Concurrent sessions per level, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    sessions: Vec<usize>,
    /// Frames per second each session sends; 0: closed loop (the next frame as soon as the
    /// last forecast arrived).
    #[arg(long, default_value_t = 25.0)]
    fps: f64,
    /// Measured seconds per level.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Unmeasured seconds before each level (after the sessions' histories fill).
    #[arg(long, default_value_t = 1.0)]
    warmup_seconds: f64,
    /// A level holds its sessions when its p99 latency stays under this, in ms.
    #[arg(long, default_value_t = 40.0)]
    p99_limit_ms: f64,
    #[command(flatten)]
    client: LoadClientArgs,
}

pub fn run(args: BenchStreamArgs) -> Result<()> {
    let opts = StreamBenchOptions {
        url: args.url,
        sessions: args.sessions,
        fps: args.fps,
        seconds: args.seconds,
        warmup_seconds: args.warmup_seconds,
        api_key: args.client.api_key,
        p99_limit_ms: args.p99_limit_ms,
    };
    run_and_print(args.client.threads, args.client.json, bench_stream::run(opts), StreamBenchReport::table)
}
