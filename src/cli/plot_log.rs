//! `posecast plot-log`: per-epoch training logs drawn as a PNG ([`posecast::eval::plot`]).

use std::path::PathBuf;

use anyhow::Result;
use posecast::eval::plot::{draw, Curve};

#[derive(clap::Args)]
pub struct PlotLogArgs {
    /// Logs to draw, each `LABEL=PATH` or a path (labelled by its file name), e.g.
    /// `posecast=weights/logs/tim-h36m-10-25.log.csv official=../shared/reference-logs/tim_official_in10_out25.csv`.
    #[arg(required = true, value_name = "[LABEL=]CSV")]
    logs: Vec<String>,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Test horizons to draw, one panel each (default: 80, 400 and 1000 where the logs have them).
    #[arg(long, value_delimiter = ',')]
    horizons: Option<Vec<u32>>,
    /// Average over these actions only (comma-separated; default: every action all logs score).
    #[arg(long)]
    actions: Option<String>,
    /// A title over the panels.
    #[arg(long)]
    title: Option<String>,
}

pub fn run(args: PlotLogArgs) -> Result<()> {
    let curves = args.logs.iter().map(|s| Curve::load(s)).collect::<Result<Vec<_>, _>>()?;
    let only = args.actions.as_deref().map(posecast::data::h36m::parse_actions).transpose()?;
    draw(&curves, &args.out, args.horizons.as_deref(), only.as_deref(), args.title.as_deref())?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}
