//! `posecast data`: what a motion-capture directory holds (`audit`), and request bodies cut
//! from its standard test windows (`request`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use posecast::data::request::{window_frames, Part};

use super::output::print_report;

#[derive(clap::Subcommand)]
pub enum DataCommand {
    /// Every recording with its frame count and SHA-256 (of the numbers, so `.txt` and
    /// `.txt.gz` agree), the files each protocol lacks, and groups of duplicated recordings.
    Audit(AuditArgs),
    /// Write a `POST /predict` body from a standard S5 test window (the observed frames as
    /// 32-joint poses, mm), or with `--part truth` the frames that follow it.
    Request(RequestArgs),
}

#[derive(clap::Args)]
pub struct AuditArgs {
    /// A Human3.6M (`S1 ... S11`) or CMU (`train/`, `test/`) directory.
    #[arg(long)]
    data: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
pub struct RequestArgs {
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
    part: Part,
    /// Output file; standard output when absent.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(command: DataCommand) -> Result<()> {
    match command {
        DataCommand::Audit(args) => {
            let report = posecast::data::audit::audit(&args.data)?;
            print_report(&report, args.json, |r| r.text())
        }
        DataCommand::Request(args) => {
            let body = window_frames(&args.data, &args.action, args.window, args.input_n, args.horizon, args.part)?;
            let json = serde_json::to_string(&body)?;
            match args.out {
                Some(path) => std::fs::write(&path, json + "\n").with_context(|| format!("writing {}", path.display()))?,
                None => println!("{json}"),
            }
            Ok(())
        }
    }
}
