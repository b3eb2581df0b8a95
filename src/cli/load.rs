//! What `bench-http` and `bench-stream` share on the command line: their last three flags, and
//! running the load on a runtime of `--threads` workers, then printing its report.

use std::future::Future;

use anyhow::Result;
use serde::Serialize;

use super::output::print_report;
use super::runtime::{runtime, Threads};

#[derive(clap::Args)]
pub struct LoadClientArgs {
    #[arg(long, env = "POSECAST_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Client threads. One is plenty on loopback, and leaves the cores to the server.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub threads: u16,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Run `load` on `threads` workers; print its report as JSON, or as its `table`.
pub fn run_and_print<R: Serialize>(
    threads: u16,
    json: bool,
    load: impl Future<Output = Result<R>>,
    table: impl FnOnce(&R) -> String,
) -> Result<()> {
    let report = runtime(Threads::Workers(threads))?.block_on(load)?;
    print_report(&report, json, table)
}
