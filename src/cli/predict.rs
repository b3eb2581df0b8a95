//! `posecast predict`: one request from a file or standard input, its response on standard
//! output; the same parsing and forecast as `POST /predict`.

use std::io::Read;
use std::path::PathBuf;

use anyhow::{Context, Result};
use posecast::backend::BackendKind;
use posecast::forecast::{forecast, prepare_with, read_json};

use super::model::load_backend;
use super::root_forecast::RootForecastArg;

#[derive(clap::Args)]
pub struct PredictArgs {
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
    #[command(flatten)]
    root_forecast: RootForecastArg,
}

pub fn run(args: PredictArgs) -> Result<()> {
    let model = load_backend(&args.weights, args.backend, args.adapter.as_deref())?;
    let body = if args.input == "-" {
        let mut body = Vec::new();
        std::io::stdin().read_to_end(&mut body).context("reading the request from standard input")?;
        body
    } else {
        std::fs::read(&args.input).with_context(|| format!("reading {}", args.input))?
    };
    let root = args.root_forecast.load()?;
    let prepared = prepare_with(read_json(&body)?, model.config(), usize::MAX, &root)?;
    let response = forecast(model.as_ref(), &prepared)?;
    println!("{}", serde_json::to_string(&response)?);
    Ok(())
}
