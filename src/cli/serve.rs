//! `posecast serve`: the flags of the HTTP server (each also an environment variable, for
//! containers), their checks, and the process around [`Server`]: weights, backend, listener,
//! warm-up, and the shutdown on SIGTERM/SIGINT with a bounded drain.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use posecast::backend::{self, Backend, BackendKind, RunningKind};
use posecast::config::ModelConfig;
use posecast::server::batcher::Fallback;
use posecast::server::demo::DemoSet;
use posecast::server::{Server, ServerOptions};
use posecast::{forecast, CpuBackend, ModelWeights};
use tokio::sync::oneshot;

use super::logging::LogFormat;
use super::runtime::{runtime, shutdown_signal, Threads};

/// Where `serve` looks for weights unless told otherwise (relative to the working directory).
pub const DEFAULT_WEIGHTS: &str = "weights/tim-h36m-10-25.safetensors";

#[derive(clap::Args)]
pub struct ServeArgs {
    /// Weight file (safetensors).
    #[arg(long, env = "POSECAST_WEIGHTS", default_value = DEFAULT_WEIGHTS)]
    weights: PathBuf,
    #[arg(long, env = "POSECAST_BACKEND", value_enum, default_value = "auto")]
    backend: BackendKind,
    /// GPU adapter to use, by a substring of its name.
    #[arg(long, env = "POSECAST_ADAPTER")]
    adapter: Option<String>,
    /// Address to listen on.
    #[arg(long, env = "POSECAST_ADDR", default_value = "0.0.0.0:8080")]
    addr: SocketAddr,
    /// Most sequences in one forward.
    #[arg(long, env = "POSECAST_MAX_BATCH", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    max_batch: u32,
    /// Longest a queued sequence waits for others to share its forward, in ms (no wait when
    /// no other request is on its way).
    #[arg(long, env = "POSECAST_MAX_DELAY_MS", default_value = "2", value_parser = parse_max_delay_ms)]
    max_delay_ms: Duration,
    /// Sequences that may wait for a forward; beyond that, 503 with Retry-After.
    #[arg(long, env = "POSECAST_QUEUE", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    queue: u32,
    /// Largest request body in bytes (413 beyond).
    #[arg(long, env = "POSECAST_MAX_BODY_BYTES", default_value_t = 4 << 20)]
    max_body_bytes: usize,
    /// Most sequences in one request (422 beyond); default --max-batch. Larger than
    /// --max-batch splits a request across forwards.
    #[arg(long, env = "POSECAST_MAX_SEQUENCES", value_parser = clap::value_parser!(u32).range(1..))]
    max_sequences: Option<u32>,
    /// Require this key (`Authorization: Bearer KEY` or `x-api-key: KEY`) on every route
    /// but /healthz and /readyz.
    #[arg(long, env = "POSECAST_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Log lines on standard error: text, or one JSON object a line.
    #[arg(long, env = "POSECAST_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// After SIGTERM/SIGINT, how long requests in flight may take to finish before the server
    /// exits anyway (status 1). Keep it below the orchestrator's grace period (compose: 30 s).
    /// A second signal exits at once.
    #[arg(long, env = "POSECAST_SHUTDOWN_TIMEOUT_S", default_value = "25", value_parser = parse_drain_seconds)]
    shutdown_timeout_s: Duration,
    /// Longest a client may take to send a request head (from its first byte), in seconds;
    /// then the connection is closed.
    #[arg(long, env = "POSECAST_HEADER_READ_TIMEOUT_S", default_value = "10", value_parser = parse_timeout_seconds)]
    header_read_timeout_s: Duration,
    /// Longest a client may take to send a request body, in seconds; then 408 and the
    /// connection is closed.
    #[arg(long, env = "POSECAST_BODY_READ_TIMEOUT_S", default_value = "30", value_parser = parse_timeout_seconds)]
    body_read_timeout_s: Duration,
    /// A connection with no request being served and no byte moving for this long, in
    /// seconds, is closed (keep-alive idle, or a client that stopped reading its response).
    #[arg(long, env = "POSECAST_IDLE_TIMEOUT_S", default_value = "60", value_parser = parse_timeout_seconds)]
    idle_timeout_s: Duration,
    /// Open connections at most; one more is answered 503 at once and closed.
    #[arg(long, env = "POSECAST_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    max_connections: u32,
    /// Streaming sessions (GET /v1/stream) open at most; one more upgrade is answered 503.
    #[arg(long, env = "POSECAST_MAX_SESSIONS", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    max_sessions: u32,
    /// A streaming session with no message from its client for this long, in seconds, is
    /// closed.
    #[arg(long, env = "POSECAST_SESSION_IDLE_S", default_value = "60", value_parser = parse_timeout_seconds)]
    session_idle_s: Duration,
    /// Messages a streaming session may send per second (a one-second burst); more are
    /// answered `rate_limited` and dropped.
    #[arg(long, env = "POSECAST_SESSION_MAX_FPS", default_value_t = 250.0)]
    session_max_fps: f64,
    /// Development only: serve seeded random weights of the paper's 10-25 model instead of
    /// --weights.
    #[arg(long, hide = true)]
    random_weights: Option<u32>,
    /// A Human3.6M directory whose S5 test windows the live page (GET /) replays, served at
    /// GET /v1/demo/windows, e.g. ../shared/data/h36m.
    #[arg(long, env = "POSECAST_DEMO_DATA")]
    demo_data: Option<PathBuf>,
}

/// `s` as a number from 0 (or, unless `zero_allowed`, above 0) to `highest`.
fn number_up_to(s: &str, highest: f64, zero_allowed: bool) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    let fits = if zero_allowed { (0.0..=highest).contains(&v) } else { v > 0.0 && v <= highest };
    match (fits, zero_allowed) {
        (true, _) => Ok(v),
        (false, true) => Err(format!("must be between 0 and {highest}")),
        (false, false) => Err(format!("must be above 0 and at most {highest}")),
    }
}

/// `--max-delay-ms`: 0 to 10000 ms.
fn parse_max_delay_ms(s: &str) -> Result<Duration, String> {
    number_up_to(s, 10_000.0, true).map(|ms| Duration::from_secs_f64(ms / 1e3))
}

/// `--shutdown-timeout-s`: 0 (no drain) to a day.
fn parse_drain_seconds(s: &str) -> Result<Duration, String> {
    number_up_to(s, 86_400.0, true).map(Duration::from_secs_f64)
}

/// The read, idle and session timeouts: above 0, at most a day.
fn parse_timeout_seconds(s: &str) -> Result<Duration, String> {
    number_up_to(s, 86_400.0, false).map(Duration::from_secs_f64)
}

impl ServeArgs {
    /// The server's options from the flags; [`ServerOptions::validate`] checks how they fit
    /// together (`--max-sequences` within `--queue`, ...).
    fn options(&self) -> Result<ServerOptions> {
        let max_batch = self.max_batch as usize;
        let opts = ServerOptions {
            max_batch,
            max_delay: self.max_delay_ms,
            queue: self.queue as usize,
            max_body_bytes: self.max_body_bytes,
            max_sequences: self.max_sequences.map_or(max_batch, |m| m as usize),
            api_key: self.api_key.clone(),
            requested_adapter: self.adapter.clone(),
            header_read_timeout: self.header_read_timeout_s,
            body_read_timeout: self.body_read_timeout_s,
            idle_timeout: self.idle_timeout_s,
            max_connections: self.max_connections as usize,
            max_sessions: self.max_sessions as usize,
            session_idle_timeout: self.session_idle_s,
            session_max_fps: self.session_max_fps,
            demo: None,
        };
        opts.validate()?;
        Ok(opts)
    }

    /// `--random-weights SEED`, or the weight file (which must exist).
    fn weights(&self) -> Result<ModelWeights> {
        if let Some(seed) = self.random_weights {
            tracing::warn!(seed, "serving RANDOM weights (--random-weights): forecasts are meaningless");
            return Ok(ModelWeights::random(&ModelConfig::paper(10, 25), seed));
        }
        let path = &self.weights;
        if !path.is_file() {
            bail!(
                "weight file {} not found: give --weights FILE (or POSECAST_WEIGHTS); the trainer writes {}",
                path.display(),
                DEFAULT_WEIGHTS
            );
        }
        ModelWeights::load(path).with_context(|| format!("loading {}", path.display()))
    }
}

pub fn run(args: ServeArgs) -> Result<()> {
    let mut opts = args.options()?;
    let weights = args.weights()?;
    forecast::check_model(&weights.config).map_err(anyhow::Error::msg)?;
    if let Some(dir) = &args.demo_data {
        let (input_n, output_n) = (weights.config.input_n, weights.config.output_n);
        let demo = DemoSet::load(dir, input_n, output_n).with_context(|| format!("--demo-data {}", dir.display()))?;
        tracing::info!(demo = %demo.summary(), dir = %dir.display(), "demo windows loaded");
        opts.demo = Some(Arc::new(demo));
    }
    let model = backend::open(&weights, args.backend, args.adapter.as_deref())?;
    tracing::info!(model = %weights.config.name, backend = model.kind().as_str(), adapter = %model.device_name(), "weights loaded");
    // A GPU server falls back to the CPU after a device failure.
    let fallback: Option<Fallback> = (model.kind() != RunningKind::Cpu).then(|| {
        let weights = weights.clone();
        Box::new(move || Ok(Box::new(CpuBackend::new(&weights)) as Box<dyn Backend>)) as Fallback
    });
    let server = Server::new(model, fallback, opts)?;

    let rt = runtime(Threads::PerCore)?;
    let outcome = rt.block_on(serve_until_stopped(server, args.addr, args.shutdown_timeout_s));
    // Not a plain drop, which would wait for blocking tasks still running after a cut-short
    // drain: the process is about to exit anyway.
    rt.shutdown_background();
    outcome
}

/// Listen, warm up, serve until a shutdown signal (or a failed warm-up), then drain for at
/// most `drain_limit`; a second signal ends the drain at once.
async fn serve_until_stopped(server: Server, addr: SocketAddr, drain_limit: Duration) -> Result<()> {
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    tracing::info!(addr = %listener.local_addr()?, "listening");
    let (failed_tx, failed_rx) = oneshot::channel::<String>();
    let warm = server.clone();
    tokio::spawn(async move {
        if let Err(e) = warm.warm_up().await {
            tracing::error!(error = %e, "warm-up failed: shutting down");
            let _ = failed_tx.send(e.to_string());
        }
    });
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let stopped = async move {
        let _ = stop_rx.await;
    };
    let mut serving = tokio::spawn(server.serve(listener, stopped));
    let failure = tokio::select! {
        _ = shutdown_signal() => None,
        Ok(e) = failed_rx => Some(e),
    };
    let _ = stop_tx.send(());
    tokio::select! {
        done = &mut serving => done.context("the server task failed")?.context("serving")?,
        _ = tokio::time::sleep(drain_limit) => {
            bail!("requests still in flight {:.1} s after the shutdown signal (--shutdown-timeout-s); exiting without them", drain_limit.as_secs_f64())
        }
        _ = shutdown_signal() => bail!("second shutdown signal: exiting without waiting for requests in flight"),
    }
    match failure {
        Some(e) => bail!("warm-up failed: {e}"),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_of_the_flags_and_their_ranges() {
        assert_eq!(parse_max_delay_ms("2"), Ok(Duration::from_secs_f64(2.0 / 1e3)));
        assert_eq!(parse_max_delay_ms("0"), Ok(Duration::ZERO));
        assert_eq!(parse_max_delay_ms("10001").unwrap_err(), "must be between 0 and 10000");
        assert_eq!(parse_drain_seconds("0"), Ok(Duration::ZERO));
        assert_eq!(parse_drain_seconds("25"), Ok(Duration::from_secs(25)));
        assert_eq!(parse_drain_seconds("-1").unwrap_err(), "must be between 0 and 86400");
        assert_eq!(parse_timeout_seconds("0.5"), Ok(Duration::from_millis(500)));
        assert_eq!(parse_timeout_seconds("86400"), Ok(Duration::from_secs(86_400)));
        for bad in ["0", "86400.5", "-3", "NaN", "inf"] {
            assert_eq!(parse_timeout_seconds(bad).unwrap_err(), "must be above 0 and at most 86400", "{bad}");
        }
        assert_eq!(parse_timeout_seconds("ten").unwrap_err(), "`ten` is not a number");
    }

    /// The defaults the flags show in `--help` are the server's own defaults.
    #[test]
    fn the_flag_defaults_are_the_servers() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Serve {
            #[command(flatten)]
            args: ServeArgs,
        }
        let parsed = Serve::try_parse_from(["serve"]).unwrap().args.options().unwrap();
        let defaults = ServerOptions::default();
        assert_eq!(
            (parsed.max_batch, parsed.max_delay, parsed.queue, parsed.max_body_bytes, parsed.max_sequences),
            (defaults.max_batch, defaults.max_delay, defaults.queue, defaults.max_body_bytes, defaults.max_sequences)
        );
        assert_eq!(
            (parsed.header_read_timeout, parsed.body_read_timeout, parsed.idle_timeout, parsed.session_idle_timeout),
            (defaults.header_read_timeout, defaults.body_read_timeout, defaults.idle_timeout, defaults.session_idle_timeout)
        );
        assert_eq!(
            (parsed.max_connections, parsed.max_sessions, parsed.session_max_fps),
            (defaults.max_connections, defaults.max_sessions, defaults.session_max_fps)
        );
    }
}
