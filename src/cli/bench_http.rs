//! `posecast bench-http`: the flags of [`posecast::client::bench_http`], which checks them
//! ([`BenchOptions::validate`]).

use anyhow::Result;
use posecast::client::bench_http::{self, BenchOptions, BenchReport};
use posecast::client::HttpUrl;

use super::load::{run_and_print, LoadClientArgs};

#[derive(clap::Args)]
pub struct BenchHttpArgs {
    /// Base URL of a running server (loopback only).
    #[arg(long)]
    url: String,
    /// Concurrent clients per level, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    concurrency: Vec<usize>,
    /// Measured seconds per level.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Unmeasured seconds before each level.
    #[arg(long, default_value_t = 1.0)]
    warmup_seconds: f64,
    /// Requests over all levels at most.
    #[arg(long, default_value_t = 1_000_000)]
    max_requests: u64,
    /// Sequences per request.
    #[arg(long, default_value_t = 1)]
    sequences: usize,
    #[command(flatten)]
    client: LoadClientArgs,
}

pub fn run(args: BenchHttpArgs) -> Result<()> {
    let opts = BenchOptions {
        url: HttpUrl::parse(&args.url)?,
        concurrency: args.concurrency,
        seconds: args.seconds,
        warmup_seconds: args.warmup_seconds,
        max_requests: args.max_requests,
        sequences: args.sequences,
        api_key: args.client.api_key,
    };
    run_and_print(args.client.threads, args.client.json, bench_http::run(opts), BenchReport::table)
}
