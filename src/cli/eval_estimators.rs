//! `posecast eval-estimators`: the models on real pose-estimator output (H36M-17 fixtures),
//! beside zero- and constant velocity ([`posecast::eval::estimators`]).

use std::path::PathBuf;

use anyhow::Result;
use posecast::backend::{Backend, BackendKind};
use posecast::eval::estimators::{evaluate_fixture, load_fixture};

use super::model::load_backend;
use super::output::print_json_pretty;
use super::root_forecast::RootForecastArg;

#[derive(clap::Args)]
pub struct EvalEstimatorsArgs {
    /// A weight file: the 22-joint model, an H36M-17 one, or, repeated, one of each (their
    /// rows in this order).
    #[arg(long = "weights", required = true)]
    weights: Vec<PathBuf>,
    /// Fixture files (`{"units", "frames": [[51 numbers], ...]}`), e.g.
    /// ../shared/fixtures/pose-estimators/mhformer_sample_video_3d.json.
    #[arg(long = "fixture", required = true)]
    fixtures: Vec<PathBuf>,
    #[arg(long)]
    markdown: bool,
    #[arg(long, conflicts_with = "markdown")]
    json: bool,
    #[command(flatten)]
    root_forecast: RootForecastArg,
    /// Also score an H36M-17 model with its input smoothed: its rows again for each value,
    /// sent as the request's `smoothing_ms` (ms, above 0) with the history the fit reaches.
    #[arg(long = "smoothing-ms", value_name = "MS")]
    smoothing_ms: Vec<f64>,
}

pub fn run(args: EvalEstimatorsArgs) -> Result<()> {
    let models = args.weights.iter().map(|w| load_backend(w, BackendKind::Cpu, None)).collect::<Result<Vec<_>>>()?;
    let models: Vec<&dyn Backend> = models.iter().map(|m| m.as_ref()).collect();
    // Every model's table has a row for the root held and for constant velocity whatever the
    // choice; the learned map's where it is given.
    let root = args.root_forecast.load()?;
    let root = root.learned();
    let mut reports = Vec::new();
    for path in &args.fixtures {
        let (frames, units) = load_fixture(path)?;
        let name = path.file_stem().map_or("fixture".into(), |s| s.to_string_lossy().into_owned());
        let report = evaluate_fixture(&models, &name, &frames, units == "m", root, &args.smoothing_ms)?;
        // Tables as each fixture is scored; JSON once, as one array.
        if !args.json {
            print!("{}", report.table(args.markdown));
            println!();
        }
        reports.push(report);
    }
    if args.json {
        print_json_pretty(&reports)?;
    }
    Ok(())
}
