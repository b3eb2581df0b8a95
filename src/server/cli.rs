//! The server's subcommands: `serve`, `healthcheck`, `bench-http` and `bench-stream`. Their arguments live
//! here so `main.rs` only names them.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use tokio::sync::oneshot;

use crate::backend::{self, BackendKind, RunningKind};
use crate::config::ModelConfig;
use crate::client::bench_http as bench;
use crate::client::bench_stream as stream_bench;
use crate::client::{healthcheck as health, HttpUrl};
use crate::server::{Server, ServerOptions};
use crate::weights::ModelWeights;

/// Where `serve` looks for weights unless told otherwise (relative to the working directory).
pub const DEFAULT_WEIGHTS: &str = "weights/tim-h36m-10-25.safetensors";

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// Weight file (safetensors).
    #[arg(long, env = "POSECAST_WEIGHTS", default_value = DEFAULT_WEIGHTS)]
    pub weights: PathBuf,
    #[arg(long, env = "POSECAST_BACKEND", value_enum, default_value = "auto")]
    pub backend: BackendKind,
    /// GPU adapter to use, by a substring of its name.
    #[arg(long, env = "POSECAST_ADAPTER")]
    pub adapter: Option<String>,
    /// Address to listen on.
    #[arg(long, env = "POSECAST_ADDR", default_value = "0.0.0.0:8080")]
    pub addr: SocketAddr,
    /// Most sequences in one forward.
    #[arg(long, env = "POSECAST_MAX_BATCH", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_batch: u32,
    /// Longest a queued sequence waits for others to share its forward, in ms (no wait when
    /// no other request is on its way).
    #[arg(long, env = "POSECAST_MAX_DELAY_MS", default_value_t = 2.0)]
    pub max_delay_ms: f64,
    /// Sequences that may wait for a forward; beyond that, 503 with Retry-After.
    #[arg(long, env = "POSECAST_QUEUE", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub queue: u32,
    /// Largest request body in bytes (413 beyond).
    #[arg(long, env = "POSECAST_MAX_BODY_BYTES", default_value_t = 4 << 20)]
    pub max_body_bytes: usize,
    /// Most sequences in one request (422 beyond); default --max-batch. Larger than
    /// --max-batch splits a request across forwards.
    #[arg(long, env = "POSECAST_MAX_SEQUENCES", value_parser = clap::value_parser!(u32).range(1..))]
    pub max_sequences: Option<u32>,
    /// Require this key (`Authorization: Bearer KEY` or `x-api-key: KEY`) on every route
    /// but /healthz and /readyz.
    #[arg(long, env = "POSECAST_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Log lines on standard error: text, or one JSON object a line.
    #[arg(long, env = "POSECAST_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// After SIGTERM/SIGINT, how long requests in flight may take to finish before the server
    /// exits anyway (status 1). Keep it below the orchestrator's grace period (compose: 30 s).
    /// A second signal exits at once.
    #[arg(long, env = "POSECAST_SHUTDOWN_TIMEOUT_S", default_value_t = 25.0)]
    pub shutdown_timeout_s: f64,
    /// Longest a client may take to send a request head (from its first byte), in seconds;
    /// then the connection is closed.
    #[arg(long, env = "POSECAST_HEADER_READ_TIMEOUT_S", default_value_t = 10.0)]
    pub header_read_timeout_s: f64,
    /// Longest a client may take to send a request body, in seconds; then 408 and the
    /// connection is closed.
    #[arg(long, env = "POSECAST_BODY_READ_TIMEOUT_S", default_value_t = 30.0)]
    pub body_read_timeout_s: f64,
    /// A connection with no request being served and no byte moving for this long, in
    /// seconds, is closed (keep-alive idle, or a client that stopped reading its response).
    #[arg(long, env = "POSECAST_IDLE_TIMEOUT_S", default_value_t = 60.0)]
    pub idle_timeout_s: f64,
    /// Open connections at most; one more is answered 503 at once and closed.
    #[arg(long, env = "POSECAST_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_connections: u32,
    /// Streaming sessions (GET /v1/stream) open at most; one more upgrade is answered 503.
    #[arg(long, env = "POSECAST_MAX_SESSIONS", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_sessions: u32,
    /// A streaming session with no message from its client for this long, in seconds, is
    /// closed.
    #[arg(long, env = "POSECAST_SESSION_IDLE_S", default_value_t = 60.0)]
    pub session_idle_s: f64,
    /// Messages a streaming session may send per second (a one-second burst); more are
    /// answered `rate_limited` and dropped.
    #[arg(long, env = "POSECAST_SESSION_MAX_FPS", default_value_t = 250.0)]
    pub session_max_fps: f64,
    /// Development only: serve seeded random weights of the paper's 10-25 model instead of
    /// --weights.
    #[arg(long, hide = true)]
    pub random_weights: Option<u32>,
    /// A Human3.6M directory whose S5 test windows the live page (GET /) replays, served at
    /// GET /v1/demo/windows, e.g. ../shared/data/h36m.
    #[arg(long, env = "POSECAST_DEMO_DATA")]
    pub demo_data: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct HealthcheckArgs {
    /// URL to probe; exit 0 on 200, 1 otherwise. Default: http://127.0.0.1:PORT/healthz with
    /// the port of POSECAST_ADDR (8080 when unset), so a container's health check follows the
    /// address its server was given.
    #[arg(long)]
    pub url: Option<String>,
    #[arg(long, default_value_t = 3.0)]
    pub timeout_s: f64,
}

#[derive(clap::Args, Debug)]
pub struct BenchHttpArgs {
    /// Base URL of a running server (loopback only).
    #[arg(long)]
    pub url: String,
    /// Concurrent clients per level, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    pub concurrency: Vec<usize>,
    /// Measured seconds per level.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Unmeasured seconds before each level.
    #[arg(long, default_value_t = 1.0)]
    pub warmup_seconds: f64,
    /// Requests over all levels at most.
    #[arg(long, default_value_t = 1_000_000)]
    pub max_requests: u64,
    /// Sequences per request.
    #[arg(long, default_value_t = 1)]
    pub sequences: usize,
    #[arg(long, env = "POSECAST_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Client threads. One is plenty on loopback, and leaves the cores to the server.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub threads: u16,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct BenchStreamArgs {
    /// The streaming endpoint of a running server (loopback only), ws://127.0.0.1:PORT/v1/stream.
    #[arg(long)]
    pub url: String,
    /// Concurrent sessions per level, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    pub sessions: Vec<usize>,
    /// Frames per second each session sends; 0: closed loop (the next frame as soon as the
    /// last forecast arrived).
    #[arg(long, default_value_t = 25.0)]
    pub fps: f64,
    /// Measured seconds per level.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Unmeasured seconds before each level (after the sessions' histories fill).
    #[arg(long, default_value_t = 1.0)]
    pub warmup_seconds: f64,
    /// A level holds its sessions when its p99 latency stays under this, in ms.
    #[arg(long, default_value_t = 40.0)]
    pub p99_limit_ms: f64,
    #[arg(long, env = "POSECAST_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Client threads.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub threads: u16,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Install the tracing subscriber on standard error: human-readable text or JSON lines.
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt().with_writer(std::io::stderr).with_env_filter(filter);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().with_current_span(true).with_span_list(false).init(),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting the async runtime")
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT: shutting down"),
        _ = term => tracing::info!("SIGTERM: shutting down"),
    }
}

pub fn serve(args: ServeArgs) -> Result<()> {
    if !(0.0..=10_000.0).contains(&args.max_delay_ms) {
        bail!("--max-delay-ms must be between 0 and 10000");
    }
    if !(0.0..=86_400.0).contains(&args.shutdown_timeout_s) {
        bail!("--shutdown-timeout-s must be between 0 and 86400");
    }
    let drain_limit = Duration::from_secs_f64(args.shutdown_timeout_s);
    let seconds = |flag: &str, s: f64| -> Result<Duration> {
        if !(s > 0.0 && s <= 86_400.0) {
            bail!("--{flag} must be above 0 and at most 86400");
        }
        Ok(Duration::from_secs_f64(s))
    };
    let max_batch = args.max_batch as usize;
    let opts = ServerOptions {
        max_batch,
        max_delay: Duration::from_secs_f64(args.max_delay_ms / 1e3),
        queue: args.queue as usize,
        max_body_bytes: args.max_body_bytes,
        max_sequences: args.max_sequences.map_or(max_batch, |m| m as usize),
        api_key: args.api_key.clone(),
        requested_adapter: args.adapter.clone(),
        header_read_timeout: seconds("header-read-timeout-s", args.header_read_timeout_s)?,
        body_read_timeout: seconds("body-read-timeout-s", args.body_read_timeout_s)?,
        idle_timeout: seconds("idle-timeout-s", args.idle_timeout_s)?,
        max_connections: args.max_connections as usize,
        max_sessions: args.max_sessions as usize,
        session_idle_timeout: seconds("session-idle-s", args.session_idle_s)?,
        session_max_fps: args.session_max_fps,
        demo: None,
    };
    opts.validate()?;

    let weights = match args.random_weights {
        Some(seed) => {
            tracing::warn!(seed, "serving RANDOM weights (--random-weights): forecasts are meaningless");
            ModelWeights::random(&ModelConfig::paper(10, 25), seed)
        }
        None => {
            let path = &args.weights;
            if !path.is_file() {
                bail!(
                    "weight file {} not found: give --weights FILE (or POSECAST_WEIGHTS); the trainer writes {}",
                    path.display(),
                    DEFAULT_WEIGHTS
                );
            }
            ModelWeights::load(path).with_context(|| format!("loading {}", path.display()))?
        }
    };
    crate::forecast::check_model(&weights.config).map_err(anyhow::Error::msg)?;
    let mut opts = opts;
    if let Some(dir) = &args.demo_data {
        let (input_n, output_n) = (weights.config.input_n, weights.config.output_n);
        let demo = crate::server::demo::DemoSet::load(dir, input_n, output_n).with_context(|| format!("--demo-data {}", dir.display()))?;
        tracing::info!(demo = %demo.summary(), dir = %dir.display(), "demo windows loaded");
        opts.demo = Some(std::sync::Arc::new(demo));
    }
    let model = backend::open(&weights, args.backend, args.adapter.as_deref())?;
    tracing::info!(
        model = %weights.config.name, backend = model.kind().as_str(), adapter = %model.device_name(),
        "weights loaded"
    );
    // A GPU server falls back to the CPU after a device failure.
    let fallback: Option<crate::server::batcher::Fallback> = (model.kind() != RunningKind::Cpu).then(|| {
        let weights = weights.clone();
        Box::new(move || Ok(Box::new(crate::cpu::CpuBackend::new(&weights)) as Box<dyn backend::Backend>))
            as crate::server::batcher::Fallback
    });
    let server = Server::new(model, fallback, opts)?;

    let rt = runtime()?;
    let outcome = rt.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(args.addr).await.with_context(|| format!("cannot listen on {}", args.addr))?;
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
        // The drain is bounded: by the timeout, and by a second signal.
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
    });
    // Not a plain drop, which would wait for blocking tasks still running after a cut-short
    // drain: the process is about to exit anyway.
    rt.shutdown_background();
    outcome
}

pub fn healthcheck(args: HealthcheckArgs) -> Result<()> {
    let url = match args.url {
        Some(u) => u,
        None => health::default_url(std::env::var("POSECAST_ADDR").ok().as_deref())?,
    };
    let timeout = health::timeout(args.timeout_s)?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(health::probe(&url, timeout))
}

pub fn bench_http(args: BenchHttpArgs) -> Result<()> {
    let opts = bench::BenchOptions {
        url: HttpUrl::parse(&args.url)?,
        concurrency: args.concurrency,
        seconds: args.seconds,
        warmup_seconds: args.warmup_seconds,
        max_requests: args.max_requests,
        sequences: args.sequences,
        api_key: args.api_key,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.threads as usize)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let report = rt.block_on(bench::run(opts))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

pub fn bench_stream(args: BenchStreamArgs) -> Result<()> {
    let opts = stream_bench::StreamBenchOptions {
        url: args.url,
        sessions: args.sessions,
        fps: args.fps,
        seconds: args.seconds,
        warmup_seconds: args.warmup_seconds,
        api_key: args.api_key,
        p99_limit_ms: args.p99_limit_ms,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.threads as usize)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let report = rt.block_on(stream_bench::run(opts))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}
