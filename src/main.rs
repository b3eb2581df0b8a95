//! The `posecast` command line: one subcommand per job.

use std::io::Read;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use posecast::backend::{Backend, BackendKind};
use posecast::baseline::ZeroVelocity;
use posecast::data::Protocol;
use posecast::{eval, forecast, ModelWeights};

#[derive(Parser)]
#[command(name = "posecast", version, about = "Human motion forecasting with TIM-GCN")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Baseline {
    ZeroVelocity,
}

#[derive(Subcommand)]
enum Command {
    /// Score a weight file or a baseline on the Human3.6M test protocol (MPJPE, mm).
    Eval {
        /// Human3.6M directory (S1 ... S11 with `{action}_{n}.txt[.gz]`).
        #[arg(long)]
        data: PathBuf,
        #[arg(long, conflicts_with = "baseline", required_unless_present = "baseline")]
        weights: Option<PathBuf>,
        #[arg(long, value_enum)]
        baseline: Option<Baseline>,
        /// Observed frames (for a baseline; a weight file sets its own).
        #[arg(long, default_value_t = 10)]
        input_n: usize,
        #[arg(long, default_value_t = 25)]
        output_n: usize,
        #[arg(long, value_enum, default_value = "standard")]
        protocol: Protocol,
        /// Actions to score, comma-separated, or `all`.
        #[arg(long, default_value = "all")]
        actions: String,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendKind,
        /// GPU adapter to use, by a substring of its name.
        #[arg(long)]
        adapter: Option<String>,
        /// Print the report as JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Forecast from a JSON request (`{"frames": [...]}` or `{"sequences": [...]}`).
    Predict {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendKind,
        /// GPU adapter to use, by a substring of its name.
        #[arg(long)]
        adapter: Option<String>,
        /// Request file, or `-` for standard input.
        #[arg(long, default_value = "-")]
        input: String,
    },
    /// Serve forecasts over HTTP: POST /predict with dynamic batching, health checks, metrics.
    Serve(posecast::server::cli::ServeArgs),
    /// Probe a server's health endpoint: exit 0 on 200 (the container's HEALTHCHECK).
    Healthcheck(posecast::server::cli::HealthcheckArgs),
    /// Load-test a running server on loopback: latency and throughput per concurrency.
    BenchHttp(posecast::server::cli::BenchHttpArgs),
}

fn load_backend(weights: &PathBuf, kind: BackendKind, adapter: Option<&str>) -> Result<Box<dyn Backend>> {
    let w = ModelWeights::load(weights).with_context(|| format!("loading {}", weights.display()))?;
    let backend = posecast::backend::open(&w, kind, adapter)?;
    tracing::info!(backend = backend.kind(), device = %backend.device_name(), model = %w.config.name, "backend ready");
    Ok(backend)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Eval { data, weights, baseline, input_n, output_n, protocol, actions, backend, adapter, json } => {
            let model: Box<dyn Backend> = match (weights, baseline) {
                (Some(w), _) => load_backend(&w, backend, adapter.as_deref())?,
                (None, Some(Baseline::ZeroVelocity)) => Box::new(ZeroVelocity::new(input_n, output_n)),
                (None, None) => bail!("give --weights FILE or --baseline zero-velocity"),
            };
            let actions = posecast::data::h36m::parse_actions(&actions)?;
            let report = eval::evaluate(model.as_ref(), &data, protocol, &actions)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report.table());
            }
        }
        Command::Predict { weights, backend, adapter, input } => {
            let model = load_backend(&weights, backend, adapter.as_deref())?;
            let mut body = Vec::new();
            if input == "-" {
                std::io::stdin().read_to_end(&mut body).context("reading the request from standard input")?;
            } else {
                body = std::fs::read(&input).with_context(|| format!("reading {input}"))?;
            }
            let prepared = forecast::parse_request(&body, model.config(), usize::MAX)?;
            let response = forecast::forecast(model.as_ref(), &prepared)?;
            println!("{}", serde_json::to_string(&response)?);
        }
        Command::Serve(args) => posecast::server::cli::serve(args)?,
        Command::Healthcheck(args) => posecast::server::cli::healthcheck(args)?,
        Command::BenchHttp(args) => posecast::server::cli::bench_http(args)?,
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let log_format = match &cli.command {
        Command::Serve(args) => args.log_format,
        _ => posecast::server::cli::LogFormat::Text,
    };
    posecast::server::cli::init_logging(log_format);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
