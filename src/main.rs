//! The `posecast` command line: one subcommand per job.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use posecast::backend::{Backend, BackendKind};
use posecast::baseline::ZeroVelocity;
use posecast::data::Protocol;
use posecast::eval::compare::{Comparison, TrainingLog};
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

/// Which dataset (and skeleton) a command works on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum DatasetArg {
    /// Human3.6M: 32 joints, 22 predicted.
    H36m,
    /// CMU-Mocap: 38 joints, 25 predicted.
    Cmu,
}

impl DatasetArg {
    fn skeleton(self) -> &'static posecast::data::skeleton::Skeleton {
        match self {
            DatasetArg::H36m => &posecast::data::skeleton::H36M,
            DatasetArg::Cmu => &posecast::data::skeleton::CMU,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum EvalFrame {
    Root,
    World,
}

#[derive(Subcommand)]
enum Command {
    /// Score a weight file or a baseline on the Human3.6M or CMU-Mocap test protocol (MPJPE, mm).
    Eval {
        /// Human3.6M directory (S1 ... S11 with `{action}_{n}.txt[.gz]`), or a CMU-Mocap one
        /// (`train/`, `test/`) with `--dataset cmu`.
        #[arg(long)]
        data: PathBuf,
        /// The test protocol: Human3.6M S5, or CMU-Mocap's test files (the paper's Table 3,
        /// beside zero-velocity). Default: the weights' own skeleton (h36m for a baseline).
        #[arg(long, value_enum)]
        dataset: Option<DatasetArg>,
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
        /// `world`: keep the recordings' real root motion and score in world coordinates
        /// (standard windows; posecast with its root forecast, zero- and constant velocity).
        #[arg(long, value_enum, default_value = "root", conflicts_with_all = ["compare_log", "with_zero_velocity", "baseline"])]
        frame: EvalFrame,
        /// Actions to score, comma-separated, or `all`.
        #[arg(long, default_value = "all")]
        actions: String,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendKind,
        /// GPU adapter to use, by a substring of its name.
        #[arg(long)]
        adapter: Option<String>,
        /// Print the report as JSON instead of a table.
        #[arg(long, conflicts_with_all = ["markdown", "compare_log", "with_zero_velocity"])]
        json: bool,
        /// Print Markdown tables (as in the README) instead of plain text.
        #[arg(long)]
        markdown: bool,
        /// Per-epoch training log to compare with, action by action: the authors' (as in
        /// `../shared/reference-logs`) or one `posecast train --log` wrote.
        #[arg(long, requires = "weights")]
        compare_log: Option<PathBuf>,
        /// The log's epoch to compare with (default: its last).
        #[arg(long, requires = "compare_log")]
        compare_epoch: Option<u32>,
        /// Row label for the log (default: its file name); the epoch is appended.
        #[arg(long, requires = "compare_log")]
        compare_label: Option<String>,
        /// Also score the zero-velocity baseline on the same windows and show it alongside.
        #[arg(long, requires = "weights")]
        with_zero_velocity: bool,
    },
    /// Two per-epoch training logs side by side, epoch by epoch: errors averaged over the
    /// actions both score, and the train loss.
    CompareLogs {
        /// Our run's log (`posecast train --log`).
        ours: PathBuf,
        /// The log to hold it against, e.g. ../shared/reference-logs/tim_official_in10_out25.csv.
        reference: PathBuf,
        /// Row label for our log.
        #[arg(long, default_value = "posecast")]
        ours_label: String,
        /// Row label for the reference log.
        #[arg(long, default_value = "official")]
        reference_label: String,
        /// Add each log's mean over (up to) the last N epochs of ours that both logs have.
        #[arg(long, default_value_t = 0, value_name = "N")]
        mean_of_last: usize,
        /// Average over these actions only (comma-separated; default: every action both logs
        /// score), e.g. all but posing and smoking, which a contaminated run saw.
        #[arg(long)]
        actions: Option<String>,
        /// Print Markdown instead of plain text.
        #[arg(long)]
        markdown: bool,
    },
    /// Inspect a motion-capture directory: its recordings, their content hashes, what the
    /// protocols lack, and every recording that repeats another's frames.
    #[command(subcommand)]
    Data(DataCommand),
    /// Draw per-epoch training logs as a PNG: validation and test error against a reference log.
    PlotLog(posecast::eval::plot::PlotLogArgs),
    /// Draw a forecast on a Human3.6M S5 test window over the truth: a strip of poses at
    /// 0 ... 1000 ms from the front and the side (PNG), and optionally the window as a GIF.
    Render(posecast::render::RenderArgs),
    /// Score the 22-joint model on real pose-estimator output (H36M-17 JSON fixtures, camera
    /// axes, y down): a sliding window, 200 and 400 ms ahead, against zero- and constant velocity.
    EvalEstimators {
        #[arg(long)]
        weights: PathBuf,
        /// Fixture files (`{"units", "frames": [[51 numbers], ...]}`), e.g.
        /// ../shared/fixtures/pose-estimators/mhformer_sample_video_3d.json.
        #[arg(long = "fixture", required = true)]
        fixtures: Vec<PathBuf>,
        #[arg(long)]
        markdown: bool,
        #[arg(long, conflicts_with = "markdown")]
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
    /// Forecasts per second and latency percentiles of a backend, per batch size.
    Bench(posecast::bench::BenchArgs),
    /// Train TIM-GCN on Human3.6M with the paper's recipe (native engine or candle, CPU).
    #[cfg(feature = "train")]
    Train(TrainArgs),
    /// Serve forecasts over HTTP: POST /predict with dynamic batching, health checks, metrics.
    Serve(posecast::server::cli::ServeArgs),
    /// Probe a server's health endpoint: exit 0 on 200 (the container's HEALTHCHECK).
    Healthcheck(posecast::server::cli::HealthcheckArgs),
    /// Load-test a running server on loopback: latency and throughput per concurrency.
    BenchHttp(posecast::server::cli::BenchHttpArgs),
    /// Load-test a running server's streaming sessions (GET /v1/stream) on loopback:
    /// frame-to-forecast latency and forecasts per second per session count.
    BenchStream(posecast::server::cli::BenchStreamArgs),
}

#[derive(Subcommand)]
enum DataCommand {
    /// Every recording with its frame count and SHA-256 (of the numbers, so `.txt` and
    /// `.txt.gz` agree), the files each protocol lacks, and groups of duplicated recordings.
    Audit {
        /// A Human3.6M (`S1 ... S11`) or CMU (`train/`, `test/`) directory.
        #[arg(long)]
        data: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write a `POST /predict` body from a standard S5 test window (the observed frames as
    /// 32-joint poses, mm), or with `--part truth` the frames that follow it.
    Request {
        /// A Human3.6M directory (`S5` is read).
        #[arg(long)]
        data: PathBuf,
        /// One action, as `posecast eval --actions` names them.
        #[arg(long, default_value = "walking")]
        action: String,
        /// Which of the action's 8 standard test windows (0 to 7).
        #[arg(long, default_value_t = 0)]
        window: usize,
        /// Observed frames (the model's input_n).
        #[arg(long, default_value_t = 10)]
        input_n: usize,
        /// Frames after the observed ones, for `--part truth`.
        #[arg(long, default_value_t = 25)]
        horizon: usize,
        #[arg(long, value_enum, default_value = "observed")]
        part: posecast::data::request::Part,
        /// Output file; standard output when absent.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[cfg(feature = "train")]
#[derive(clap::Args)]
struct TrainArgs {
    /// Human3.6M directory, or a CMU-Mocap one with `--dataset cmu`.
    #[arg(long)]
    data: PathBuf,
    /// Train on Human3.6M (S1, S6-S9; validation S11) or CMU-Mocap (its train split, 8 actions).
    #[arg(long, value_enum, default_value = "h36m")]
    dataset: DatasetArg,
    /// TIM bank layout of the paper's ablation: subsequence lengths `5-10` (the paper's model)
    /// or `5-10-15` (needs `--input-n 15`); kernels grow with the length unless
    /// `--constant-kernels`.
    #[arg(long, default_value = "5-10")]
    tim: String,
    /// Kernels of constant width 2 and 3 in every TIM bank (the ablation's other variant).
    #[arg(long)]
    constant_kernels: bool,
    #[arg(long, default_value_t = 10)]
    input_n: usize,
    #[arg(long, default_value_t = 25)]
    output_n: usize,
    /// Where the best-on-validation weights go.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 50)]
    epochs: usize,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 5e-4)]
    lr: f64,
    /// Multiply the learning rate by `lr_gamma` every this many epochs.
    #[arg(long, default_value_t = 2)]
    lr_decay_every: usize,
    #[arg(long, default_value_t = 0.96)]
    lr_gamma: f64,
    #[arg(long, default_value_t = 0.5)]
    dropout: f32,
    /// Gradient-norm clip (0 disables).
    #[arg(long, default_value_t = 1.0)]
    max_norm: f64,
    /// Stop (with a checkpoint) after this long, e.g. `2h`, `45m`, `90s`, `2h10m`.
    #[arg(long, value_parser = parse_duration)]
    time_budget: Option<std::time::Duration>,
    /// Stop (with a checkpoint) after this many training samples.
    #[arg(long)]
    max_samples: Option<u64>,
    /// Continue from a checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Checkpoint path (default: OUT with `.ckpt.safetensors`).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Per-epoch CSV log (default: OUT with `.log.csv`).
    #[arg(long)]
    log: Option<PathBuf>,
    /// Minutes between checkpoints.
    #[arg(long, default_value_t = 5.0)]
    checkpoint_minutes: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Skip the standard test protocol after each epoch.
    #[arg(long)]
    no_test: bool,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
    /// Training engine: the fast native backward, or candle's autograd.
    #[arg(long, value_enum, default_value = "native")]
    engine: posecast::train::EngineKind,
    /// Keep training and validation recordings that repeat a test recording (the data audit
    /// drops them otherwise), to reproduce a published run on a defective copy of the data; the
    /// exported weights then list them in `test_duplicates_kept`.
    #[arg(long)]
    allow_test_duplicates: bool,
}

/// `2h`, `45m`, `90s`, `1.5h`, or a sum of them such as `2h10m` or `1h 30m`.
#[cfg(feature = "train")]
fn parse_duration(s: &str) -> Result<std::time::Duration, String> {
    let text = s.trim();
    let bad = || format!("`{text}` is not a duration like 2h, 45m, 90s or 2h10m");
    let mut rest = text;
    let mut secs = 0.0;
    while !rest.is_empty() {
        let num_end = rest.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(rest.len());
        let (num, tail) = rest.split_at(num_end);
        let unit_end = tail.find(|c: char| !c.is_ascii_alphabetic()).unwrap_or(tail.len());
        let (unit, tail) = tail.split_at(unit_end);
        let v: f64 = num.parse().map_err(|_| bad())?;
        secs += v * match unit {
            "h" => 3600.0,
            "m" | "min" => 60.0,
            "s" => 1.0,
            // A bare number is seconds, but only on its own: `2h30` is ambiguous.
            "" if num_end == rest.len() && secs == 0.0 => 1.0,
            "" => return Err(bad()),
            _ => return Err(format!("unknown unit `{unit}` in `{text}` (use h, m or s)")),
        };
        rest = tail.trim_start();
    }
    if !(secs > 0.0 && secs.is_finite()) {
        return Err(format!("`{text}` must be a positive duration"));
    }
    Ok(std::time::Duration::from_secs_f64(secs))
}

#[cfg(feature = "train")]
fn run_train(a: TrainArgs) -> Result<()> {
    use posecast::train::{train, TrainOptions};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let mut opts = match a.dataset {
        DatasetArg::H36m => TrainOptions::paper(a.data, a.input_n, a.output_n, a.out),
        DatasetArg::Cmu => TrainOptions::paper_cmu(a.data, a.input_n, a.output_n, a.out),
    };
    opts.tim = posecast::config::TimLayout::parse(&a.tim, a.constant_kernels)?;
    opts.epochs = a.epochs;
    opts.batch = a.batch;
    opts.lr = a.lr;
    opts.lr_decay_every = a.lr_decay_every;
    opts.lr_gamma = a.lr_gamma;
    opts.dropout = a.dropout;
    opts.max_norm = (a.max_norm > 0.0).then_some(a.max_norm);
    opts.time_budget = a.time_budget;
    opts.max_samples = a.max_samples;
    opts.resume = a.resume;
    opts.seed = a.seed;
    opts.test_each_epoch = !a.no_test;
    opts.progress = !a.quiet;
    opts.engine = a.engine;
    opts.allow_test_duplicates = a.allow_test_duplicates;
    opts.checkpoint_every = std::time::Duration::from_secs_f64(a.checkpoint_minutes * 60.0);
    if let Some(c) = a.checkpoint {
        opts.checkpoint = c;
    }
    if let Some(l) = a.log {
        opts.log_csv = l;
    }
    if !(0.0..1.0).contains(&opts.dropout) || opts.batch < 2 {
        bail!("dropout must be in [0, 1) and batch at least 2");
    }
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        eprintln!("\ninterrupted: saving a checkpoint at the next step");
        flag.store(true, Ordering::Relaxed);
    })
    .context("installing the Ctrl-C handler")?;
    let outcome = train(&opts, stop)?;
    let dropped = &outcome.data.test_duplicates;
    if !dropped.is_empty() {
        eprintln!(
            "{} {} recordings that repeat test recordings ({} windows)",
            if outcome.data.test_duplicates_kept { "kept" } else { "left out" },
            dropped.len(),
            outcome.data.windows_removed
        );
    }
    eprintln!(
        "trained {} samples in total ({:.1} samples/s this run), epoch {}, best validation {:?}; checkpoint {}",
        outcome.state.samples_seen,
        outcome.samples_per_s,
        outcome.state.epoch,
        outcome.state.best_validation,
        opts.checkpoint.display()
    );
    Ok(())
}

fn load_backend(weights: &Path, kind: BackendKind, adapter: Option<&str>) -> Result<Box<dyn Backend>> {
    let w = ModelWeights::load(weights).with_context(|| format!("loading {}", weights.display()))?;
    forecast::check_model(&w.config).map_err(anyhow::Error::msg)?;
    let backend = posecast::backend::open(&w, kind, adapter)?;
    tracing::info!(backend = backend.kind().as_str(), device = %backend.device_name(), model = %w.config.name, "backend ready");
    Ok(backend)
}

/// Before scoring: warn when the weights learnt from a recording that repeats a test
/// recording of this data directory, or do not say what they learnt from.
fn warn_of_test_leaks(weights: &Path, data: &Path) -> Result<()> {
    let w = ModelWeights::load(weights).with_context(|| format!("loading {}", weights.display()))?;
    let audit = posecast::data::audit::audit(data)?;
    for leak in audit.test_leaks() {
        tracing::warn!("data audit: {} is {} test recording {}", leak.file, leak.how, leak.test_file);
    }
    match w.train_recordings().with_context(|| format!("reading the metadata of {}", weights.display()))? {
        None => tracing::warn!(
            "{} does not list the recordings it was trained on (train_recordings): it cannot be checked against the test set",
            weights.display()
        ),
        Some(trained) => {
            for r in trained {
                let same = audit.recordings.iter().filter(|t| audit.is_test(&t.file) && t.sha256 == r.sha256);
                for t in same {
                    tracing::warn!("{} was trained on {}, whose frames are those of test recording {}", weights.display(), r.file, t.file);
                }
            }
        }
    }
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Eval {
            data,
            dataset,
            weights,
            baseline,
            input_n,
            output_n,
            protocol,
            frame,
            actions,
            backend,
            adapter,
            json,
            markdown,
            compare_log,
            compare_epoch,
            compare_label,
            with_zero_velocity,
        } => {
            // Read the log first: a bad path fails before minutes of scoring, not after.
            let log = compare_log.as_deref().map(TrainingLog::load).transpose()?;
            let skeleton = dataset.map(DatasetArg::skeleton);
            let model: Box<dyn Backend> = match (&weights, baseline) {
                (Some(w), _) => load_backend(w, backend, adapter.as_deref())?,
                (None, Some(Baseline::ZeroVelocity)) => {
                    Box::new(ZeroVelocity::for_skeleton(skeleton.unwrap_or(&posecast::data::skeleton::H36M), input_n, output_n))
                }
                (None, None) => bail!("give --weights FILE or --baseline zero-velocity"),
            };
            let skeleton = skeleton.unwrap_or(model.config().skeleton);
            if skeleton != model.config().skeleton {
                bail!(
                    "{} forecasts the {} skeleton; it cannot be scored on {}",
                    model.config().name,
                    model.config().skeleton.dataset,
                    skeleton.dataset
                );
            }
            if skeleton.name == "cmu" {
                if frame == EvalFrame::World || log.is_some() || protocol != Protocol::Standard {
                    bail!("--dataset cmu scores the CMU test windows only (no --frame world, --compare-log or --protocol all)");
                }
                let actions = posecast::data::cmu::parse_actions(&actions)?;
                if let Some(w) = &weights {
                    warn_of_test_leaks(w, &data)?;
                }
                let report = eval::evaluate_cmu(model.as_ref(), &data, &actions)?;
                let c = model.config();
                let zero = ZeroVelocity::for_skeleton(skeleton, c.input_n, c.output_n);
                let zero_report = (weights.is_some() && !json).then(|| eval::evaluate_cmu(&zero, &data, &actions)).transpose()?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&report)?);
                } else {
                    print!("{}", eval::cmu_table(&report, zero_report.as_ref(), markdown));
                }
                return Ok(());
            }
            let actions = posecast::data::h36m::parse_actions(&actions)?;
            if let Some(w) = &weights {
                warn_of_test_leaks(w, &data)?;
            }
            if frame == EvalFrame::World {
                if protocol != Protocol::Standard {
                    bail!("--frame world scores the standard windows only");
                }
                let report = eval::world::evaluate_world(model.as_ref(), &data, &actions)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&report)?);
                } else {
                    print!("{}", report.table(markdown));
                }
                return Ok(());
            }
            let report = eval::evaluate(model.as_ref(), &data, protocol, &actions)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else if log.is_none() && !with_zero_velocity {
                print!("{}", report.table(markdown));
            } else {
                let label =
                    weights.as_deref().and_then(Path::file_stem).map_or("posecast".into(), |s| format!("posecast {}", s.to_string_lossy()));
                let mut table = Comparison::new(&label, &report);
                if let Some(log) = &log {
                    let name =
                        compare_label.unwrap_or_else(|| log.path().file_stem().map_or("log".into(), |s| s.to_string_lossy().into_owned()));
                    table.push_log(&name, log, compare_epoch)?;
                }
                if with_zero_velocity {
                    let c = model.config();
                    let zero = ZeroVelocity::new(c.input_n, c.output_n);
                    table.push_report("zero-velocity", &eval::evaluate(&zero, &data, protocol, &actions)?);
                }
                print!("{}", table.render(markdown));
            }
        }
        Command::EvalEstimators { weights, fixtures, markdown, json } => {
            let model = load_backend(&weights, BackendKind::Cpu, None)?;
            let mut reports = Vec::new();
            for path in &fixtures {
                let (frames, units) = posecast::eval::estimators::load_fixture(path)?;
                let name = path.file_stem().map_or("fixture".into(), |s| s.to_string_lossy().into_owned());
                let report = posecast::eval::estimators::evaluate_fixture(model.as_ref(), &name, &frames, units == "m")?;
                if !json {
                    print!("{}", report.table(markdown));
                    println!();
                }
                reports.push(report);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&reports)?);
            }
        }
        Command::CompareLogs { ours, reference, ours_label, reference_label, mean_of_last, actions, markdown } => {
            let (ours, reference) = (TrainingLog::load(&ours)?, TrainingLog::load(&reference)?);
            let only = actions.as_deref().map(posecast::data::h36m::parse_actions).transpose()?;
            let table =
                eval::compare::epoch_table(&ours, &ours_label, &reference, &reference_label, mean_of_last, only.as_deref(), markdown)?;
            print!("{table}");
        }
        Command::Data(DataCommand::Audit { data, json }) => {
            let report = posecast::data::audit::audit(&data)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report.text());
            }
        }
        Command::Data(DataCommand::Request { data, action, window, input_n, horizon, part, out }) => {
            let body = posecast::data::request::window_frames(&data, &action, window, input_n, horizon, part)?;
            let json = serde_json::to_string(&body)?;
            match out {
                Some(path) => std::fs::write(&path, json + "\n").with_context(|| format!("writing {}", path.display()))?,
                None => println!("{json}"),
            }
        }
        Command::PlotLog(args) => posecast::eval::plot::run(&args)?,
        Command::Render(args) => posecast::render::run(&args)?,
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
        #[cfg(feature = "train")]
        Command::Train(args) => run_train(args)?,
        Command::Bench(args) => posecast::bench::run(&args)?,
        Command::Serve(args) => posecast::server::cli::serve(args)?,
        Command::Healthcheck(args) => posecast::server::cli::healthcheck(args)?,
        Command::BenchHttp(args) => posecast::server::cli::bench_http(args)?,
        Command::BenchStream(args) => posecast::server::cli::bench_stream(args)?,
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

#[cfg(all(test, feature = "train"))]
mod tests {
    use super::parse_duration;

    #[test]
    fn durations_parse_alone_and_summed() {
        let secs = |s: &str| parse_duration(s).map(|d| d.as_secs_f64());
        assert_eq!(secs("2h"), Ok(7200.0));
        assert_eq!(secs("45m"), Ok(2700.0));
        assert_eq!(secs("90s"), Ok(90.0));
        assert_eq!(secs("90"), Ok(90.0));
        assert_eq!(secs("1.5h"), Ok(5400.0));
        assert_eq!(secs("2h10m"), Ok(7800.0));
        assert_eq!(secs(" 1h 30m 15s "), Ok(5415.0));
        assert_eq!(secs("10min"), Ok(600.0));
        for bad in ["", "h", "2x", "2h30", "-5m", "0s", "1..5h", "m5"] {
            assert!(parse_duration(bad).is_err(), "{bad:?} should be refused");
        }
        assert!(parse_duration("2d").unwrap_err().contains("unknown unit `d`"));
    }
}
