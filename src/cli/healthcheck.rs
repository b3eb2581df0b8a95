//! `posecast healthcheck`: the flags of [`posecast::client::healthcheck`].

use anyhow::Result;
use posecast::client::healthcheck::{default_url, probe, timeout};

use super::runtime::{runtime, Threads};

#[derive(clap::Args)]
pub struct HealthcheckArgs {
    /// URL to probe; exit 0 on 200, 1 otherwise. Default: http://127.0.0.1:PORT/healthz with
    /// the port of POSECAST_ADDR (8080 when unset), so a container's health check follows the
    /// address its server was given.
    #[arg(long)]
    url: Option<String>,
    #[arg(long, default_value_t = 3.0)]
    timeout_s: f64,
}

pub fn run(args: HealthcheckArgs) -> Result<()> {
    let url = match args.url {
        Some(u) => u,
        None => default_url(std::env::var("POSECAST_ADDR").ok().as_deref())?,
    };
    let timeout = timeout(args.timeout_s)?;
    runtime(Threads::Caller)?.block_on(probe(&url, timeout))
}
