//! `posecast render`: a forecast drawn over the truth on one of an action's standard S5 test
//! windows, as a PNG strip and optionally a GIF ([`posecast::render`] builds and draws it).

use std::path::PathBuf;

use anyhow::Result;
use posecast::render::{draw, forecast_clip};

#[derive(clap::Args)]
pub struct RenderArgs {
    /// Human3.6M directory (the test windows are S5's).
    #[arg(long)]
    data: PathBuf,
    /// One action, e.g. walking, discussion, directions.
    #[arg(long)]
    action: String,
    /// Which of the action's 8 standard test windows (0-3 from subaction 1, 4-7 from 2).
    #[arg(long, default_value_t = 0)]
    window: usize,
    /// Weight file (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// The strip to write (PNG).
    #[arg(long)]
    out: PathBuf,
    /// Also write the whole window, observed frames then forecast, as an animated GIF.
    #[arg(long)]
    gif: Option<PathBuf>,
}

pub fn run(args: RenderArgs) -> Result<()> {
    let clip = forecast_clip(&args.weights, &args.data, &args.action, args.window)?;
    draw::write_strip(&clip, &args.out)?;
    eprintln!("wrote {}", args.out.display());
    if let Some(gif) = &args.gif {
        draw::write_gif(&clip, gif)?;
        eprintln!("wrote {}", gif.display());
    }
    Ok(())
}
