//! `posecast serve`: the flags of the HTTP server (each also an environment variable, for
//! containers), their checks, and the process around [`Server`]: weights, backend, listener,
//! warm-up, and the shutdown on SIGTERM/SIGINT with a bounded drain.
//!
//! `--weights` names one weight file (or `POSECAST_WEIGHTS` does), is repeated for several,
//! or names a directory (every `*.safetensors` in it, sorted by file name): each file is one
//! served model, in that order, the first the default (see
//! [`posecast::server::models`] for which model answers a request). Every model gets its own
//! backend of `--backend` (a GPU one with the CPU as its fallback) and its own batcher.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use posecast::backend::{self, Backend, BackendKind, RunningKind};
use posecast::config::ModelConfig;
use posecast::server::batcher::Fallback;
use posecast::server::demo::DemoSet;

use super::root_forecast::RootForecastArg;
use posecast::server::models::ModelBackend;
use posecast::server::options::{DurationRange, BODY_READ_TIMEOUT, HEADER_READ_TIMEOUT, IDLE_TIMEOUT, MAX_DELAY, SESSION_IDLE_TIMEOUT};
use posecast::server::{Server, ServerOptions};
use posecast::{forecast, CpuBackend, ModelWeights};
use tokio::sync::oneshot;

use super::logging::LogFormat;
use super::runtime::{runtime, shutdown_signal, Threads};

/// The models `serve` serves unless told otherwise (relative to the working directory): the
/// shipped 22-joint model, the default, and beside it the H36M-17 one, so that pose-estimator
/// frames (51 values) are forecast out of the box as well as the benchmark's own.
pub const DEFAULT_WEIGHTS: [&str; 2] = ["weights/tim-h36m-10-25.safetensors", "weights/tim-h36m17-10-25.safetensors"];

#[derive(clap::Args)]
pub struct ServeArgs {
    /// Weight file (safetensors), or a directory of them (every *.safetensors, sorted).
    /// Repeat it to serve several models; the first is the default. Unless given: the shipped
    /// 22-joint model and the H36M-17 one.
    #[arg(long, env = "POSECAST_WEIGHTS", default_values = DEFAULT_WEIGHTS)]
    weights: Vec<PathBuf>,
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
    #[arg(long, env = "POSECAST_MAX_DELAY_MS", default_value = "2", value_parser = |s: &str| MAX_DELAY.parse(s))]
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
    #[arg(long, env = "POSECAST_SHUTDOWN_TIMEOUT_S", default_value = "25", value_parser = |s: &str| SHUTDOWN_TIMEOUT.parse(s))]
    shutdown_timeout_s: Duration,
    /// Longest a client may take to send a request head (from its first byte), in seconds;
    /// then the connection is closed.
    #[arg(long, env = "POSECAST_HEADER_READ_TIMEOUT_S", default_value = "10", value_parser = |s: &str| HEADER_READ_TIMEOUT.parse(s))]
    header_read_timeout_s: Duration,
    /// Longest a client may take to send a request body, in seconds; then 408 and the
    /// connection is closed.
    #[arg(long, env = "POSECAST_BODY_READ_TIMEOUT_S", default_value = "30", value_parser = |s: &str| BODY_READ_TIMEOUT.parse(s))]
    body_read_timeout_s: Duration,
    /// A connection with no request being served and no byte moving for this long, in
    /// seconds, is closed (keep-alive idle, or a client that stopped reading its response).
    #[arg(long, env = "POSECAST_IDLE_TIMEOUT_S", default_value = "60", value_parser = |s: &str| IDLE_TIMEOUT.parse(s))]
    idle_timeout_s: Duration,
    /// Open connections at most; one more is answered 503 at once and closed.
    #[arg(long, env = "POSECAST_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    max_connections: u32,
    /// Streaming sessions (GET /v1/stream) open at most; one more upgrade is answered 503.
    #[arg(long, env = "POSECAST_MAX_SESSIONS", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65536))]
    max_sessions: u32,
    /// A streaming session with no message from its client for this long, in seconds, is
    /// closed.
    #[arg(long, env = "POSECAST_SESSION_IDLE_S", default_value = "60", value_parser = |s: &str| SESSION_IDLE_TIMEOUT.parse(s))]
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
    #[command(flatten)]
    root_forecast: RootForecastArg,
    /// Smooth the observed frames of requests (and streams) that give no `smoothing_ms` of
    /// their own: the standard deviation, in ms, of a Gaussian-weighted local linear fit over
    /// time, for jittery pose-estimator input; 0 for none.
    #[arg(long, env = "POSECAST_SMOOTHING_MS", default_value_t = 0.0, value_name = "MS")]
    smoothing_ms: f64,
}

/// `--shutdown-timeout-s`: 0 (no drain) to a day. The other durations' ranges are the
/// server options' own ([`posecast::server::options`]).
const SHUTDOWN_TIMEOUT: DurationRange = DurationRange::seconds("--shutdown-timeout-s", true, 86_400.0);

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
            root_forecast: Arc::new(self.root_forecast.load()?),
            smoothing_ms: self.smoothing_ms,
        };
        opts.validate()?;
        Ok(opts)
    }

    /// `--random-weights SEED`, or every weight file `--weights` names, in order, each loaded.
    fn weights(&self) -> Result<Vec<ModelWeights>> {
        if let Some(seed) = self.random_weights {
            tracing::warn!(seed, "serving RANDOM weights (--random-weights): forecasts are meaningless");
            return Ok(vec![ModelWeights::random(&ModelConfig::paper(10, 25), seed)]);
        }
        let files = weight_files(&self.weights)?;
        let mut loaded: Vec<(PathBuf, ModelWeights)> = Vec::with_capacity(files.len());
        for path in files {
            let weights = ModelWeights::load(&path).with_context(|| format!("loading {}", path.display()))?;
            if let Some(seed) = weights.random_seed() {
                tracing::warn!(file = %path.display(), model = %weights.config.name, seed, "serving RANDOM weights (posecast random-weights): their forecasts are meaningless");
            }
            forecast::check_model(&weights.config).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            if let Some((other, _)) = loaded.iter().find(|(_, w)| w.config.name == weights.config.name) {
                bail!(
                    "{} and {} are both the model `{}`: each served model needs its own name",
                    other.display(),
                    path.display(),
                    weights.config.name
                );
            }
            loaded.push((path, weights));
        }
        Ok(loaded.into_iter().map(|(_, w)| w).collect())
    }
}

/// The weight files `--weights` names: each file as given, each directory's `*.safetensors`
/// sorted by name; a path that is neither, or a directory without one, is an error naming it.
fn weight_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for path in paths {
        if path.is_dir() {
            let entries = std::fs::read_dir(path).with_context(|| format!("--weights {}: cannot read the directory", path.display()))?;
            let mut found = Vec::new();
            for entry in entries {
                let entry = entry.with_context(|| format!("--weights {}: cannot read the directory", path.display()))?;
                let p = entry.path();
                if p.extension().is_some_and(|e| e == "safetensors") && p.is_file() {
                    found.push(p);
                }
            }
            if found.is_empty() {
                bail!("--weights {}: the directory holds no *.safetensors file", path.display());
            }
            found.sort();
            files.extend(found);
        } else if path.is_file() {
            files.push(path.clone());
        } else {
            bail!(
                "weight file {} not found: give --weights FILE or DIR (or POSECAST_WEIGHTS); the shipped models are {}",
                path.display(),
                DEFAULT_WEIGHTS.join(" and ")
            );
        }
    }
    Ok(files)
}

/// A server for `weights`' models, each on its own backend of `kind` (a GPU one falls back
/// to the CPU after a device failure).
fn open_models(weights: &[ModelWeights], kind: BackendKind, adapter: Option<&str>) -> Result<Vec<ModelBackend>> {
    let mut backends = Vec::with_capacity(weights.len());
    for w in weights {
        let backend = backend::open(w, kind, adapter)?;
        tracing::info!(model = %w.config.name, backend = backend.kind().as_str(), adapter = %backend.device_name(), "weights loaded");
        let fallback: Option<Fallback> = (backend.kind() != RunningKind::Cpu).then(|| {
            let w = w.clone();
            Box::new(move || Ok(Box::new(CpuBackend::new(&w)) as Box<dyn Backend>)) as Fallback
        });
        backends.push(ModelBackend { backend, fallback });
    }
    Ok(backends)
}

pub fn run(args: ServeArgs) -> Result<()> {
    let mut opts = args.options()?;
    let weights = args.weights()?;
    let default = &weights[0].config;
    if let Some(dir) = &args.demo_data {
        let demo = DemoSet::load(dir, default.input_n, default.output_n).with_context(|| format!("--demo-data {}", dir.display()))?;
        tracing::info!(demo = %demo.summary(), dir = %dir.display(), "demo windows loaded");
        opts.demo = Some(Arc::new(demo));
    }
    let server = Server::with_models(open_models(&weights, args.backend, args.adapter.as_deref())?, opts)?;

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

    /// The flags parse through the options' own ranges: the same words as `validate`.
    #[test]
    fn durations_of_the_flags_and_their_ranges() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Serve {
            #[command(flatten)]
            args: ServeArgs,
        }
        // `--flag=value`, so that a negative number is not taken for a flag.
        let refusal = |flag: &str, value: &str| match Serve::try_parse_from(["serve".to_string(), format!("{flag}={value}")]) {
            Ok(_) => panic!("{flag} {value} accepted"),
            Err(e) => e.to_string(),
        };
        assert!(refusal("--max-delay-ms", "10001").contains("must be between 0 and 10000"));
        assert!(refusal("--shutdown-timeout-s", "-1").contains("must be between 0 and 86400"));
        for flag in ["--header-read-timeout-s", "--body-read-timeout-s", "--idle-timeout-s", "--session-idle-s"] {
            let e = refusal(flag, "0");
            assert!(e.contains(flag) && e.contains("must be above 0 and at most 86400"), "{e}");
        }
        assert!(refusal("--idle-timeout-s", "ten").contains("`ten` is not a number"));
        assert_eq!(SHUTDOWN_TIMEOUT.parse("0"), Ok(Duration::ZERO));
        assert_eq!(SHUTDOWN_TIMEOUT.parse("25"), Ok(Duration::from_secs(25)));
        let parsed = Serve::try_parse_from(["serve", "--max-delay-ms", "0", "--idle-timeout-s", "0.5"]).unwrap().args;
        assert_eq!((parsed.max_delay_ms, parsed.idle_timeout_s), (Duration::ZERO, Duration::from_millis(500)));
    }

    #[test]
    fn weights_name_files_and_directories_of_them() {
        let dir = std::env::temp_dir().join(format!("posecast-weight-files-{}", std::process::id()));
        let (a, b) = (dir.join("a"), dir.join("b"));
        std::fs::create_dir_all(&a).unwrap();
        std::fs::create_dir_all(&b).unwrap();
        for name in ["z.safetensors", "m.safetensors", "notes.txt"] {
            std::fs::write(a.join(name), b"").unwrap();
        }
        let file = dir.join("one.safetensors");
        std::fs::write(&file, b"").unwrap();
        let files = weight_files(&[file.clone(), a.clone()]).unwrap();
        assert_eq!(files, [file, a.join("m.safetensors"), a.join("z.safetensors")]);
        let empty = weight_files(std::slice::from_ref(&b)).unwrap_err().to_string();
        assert!(empty.contains(&b.display().to_string()) && empty.contains("no *.safetensors"), "{empty}");
        let missing = weight_files(&[dir.join("nope.safetensors")]).unwrap_err().to_string();
        assert!(missing.contains("nope.safetensors") && missing.contains("not found"), "{missing}");
        std::fs::remove_dir_all(&dir).unwrap();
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
