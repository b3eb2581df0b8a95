//! `posecast train`: the paper's recipe on Human3.6M or CMU-Mocap, after the data audit, with
//! checkpoints (on a timer, at the budget's end and on Ctrl-C) to resume from.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use posecast::config::TimLayout;
use posecast::data::skeleton::{CMU, H36M17};
use posecast::train::{train, EngineKind, TrainOptions};

use super::dataset::{model_skeleton, DatasetArg, ModelLayout};
use super::duration::parse_duration;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Human3.6M directory, or a CMU-Mocap one with `--dataset cmu`.
    #[arg(long)]
    data: PathBuf,
    /// Train on Human3.6M (S1, S6-S9; validation S11) or CMU-Mocap (its train split, 8 actions).
    #[arg(long, value_enum, default_value = "h36m")]
    dataset: DatasetArg,
    /// The joints a Human3.6M model forecasts: `h36m-22` (the paper's model: 22 joints, 66
    /// graph nodes; serves 66- and 96-value frames) or `h36m-17` (the 17 joints of 3D pose
    /// estimators, 14 of them predicted, 42 nodes; serves 51-value frames). The same data,
    /// windows, recipe and validation; the per-epoch test scores the model's own joints.
    #[arg(long, value_enum)]
    layout: Option<ModelLayout>,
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
    #[arg(long, default_value_t = 16, value_parser = parse_batch)]
    batch: usize,
    #[arg(long, default_value_t = 5e-4)]
    lr: f64,
    /// Multiply the learning rate by `lr_gamma` every this many epochs.
    #[arg(long, default_value_t = 2)]
    lr_decay_every: usize,
    #[arg(long, default_value_t = 0.96)]
    lr_gamma: f64,
    #[arg(long, default_value_t = 0.5, value_parser = parse_dropout)]
    dropout: f32,
    /// Gradient-norm clip (0 disables).
    #[arg(long, default_value_t = 1.0)]
    max_norm: f64,
    /// Stop (with a checkpoint) after this long, e.g. `2h`, `45m`, `90s`, `2h10m`.
    #[arg(long, value_parser = parse_duration)]
    time_budget: Option<Duration>,
    /// Stop (with a checkpoint) after this many training samples in this run (a resumed run counts
    /// from where it resumed, not from the checkpoint's total).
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
    #[arg(long, default_value = "5", value_parser = parse_minutes)]
    checkpoint_minutes: Duration,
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
    engine: EngineKind,
    /// Keep training and validation recordings that repeat a test recording (the data audit
    /// drops them otherwise), to reproduce a published run on a defective copy of the data; the
    /// exported weights then list them in `test_duplicates_kept`.
    #[arg(long)]
    allow_test_duplicates: bool,
}

/// `--batch`: at least 2 sequences (the batch statistics of BatchNorm need two).
fn parse_batch(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(b) if b >= 2 => Ok(b),
        _ => Err(format!("`{s}` is not a batch size of at least 2")),
    }
}

/// `--dropout`: a probability in [0, 1).
fn parse_dropout(s: &str) -> Result<f32, String> {
    let p: f32 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if !(0.0..1.0).contains(&p) {
        return Err("must be in [0, 1)".into());
    }
    Ok(p)
}

/// `--checkpoint-minutes`: any number of minutes a `Duration` holds (0: after every step).
fn parse_minutes(s: &str) -> Result<Duration, String> {
    let m: f64 = s.parse().map_err(|_| format!("`{s}` is not a number of minutes"))?;
    Duration::try_from_secs_f64(m * 60.0).map_err(|_| format!("`{s}` minutes is not a time between checkpoints"))
}

impl TrainArgs {
    fn options(self) -> Result<TrainOptions> {
        let skeleton = model_skeleton(self.dataset, self.layout)?;
        let mut opts = if skeleton == &CMU {
            TrainOptions::paper_cmu(self.data, self.input_n, self.output_n, self.out)
        } else if skeleton == &H36M17 {
            TrainOptions::paper_h36m17(self.data, self.input_n, self.output_n, self.out)
        } else {
            TrainOptions::paper(self.data, self.input_n, self.output_n, self.out)
        };
        opts.tim = TimLayout::parse(&self.tim, self.constant_kernels)?;
        opts.epochs = self.epochs;
        opts.batch = self.batch;
        opts.lr = self.lr;
        opts.lr_decay_every = self.lr_decay_every;
        opts.lr_gamma = self.lr_gamma;
        opts.dropout = self.dropout;
        opts.max_norm = (self.max_norm > 0.0).then_some(self.max_norm);
        opts.time_budget = self.time_budget;
        opts.max_samples = self.max_samples;
        opts.resume = self.resume;
        opts.seed = self.seed;
        opts.test_each_epoch = !self.no_test;
        opts.progress = !self.quiet;
        opts.engine = self.engine;
        opts.allow_test_duplicates = self.allow_test_duplicates;
        opts.checkpoint_every = self.checkpoint_minutes;
        if let Some(c) = self.checkpoint {
            opts.checkpoint = c;
        }
        if let Some(l) = self.log {
            opts.log_csv = l;
        }
        Ok(opts)
    }
}

pub fn run(args: TrainArgs) -> Result<()> {
    let opts = args.options()?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn options_of(extra: &[&str]) -> Result<TrainOptions> {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: TrainArgs,
        }
        let argv = ["train", "--data", "d", "--out", "m.safetensors"].into_iter().chain(extra.iter().copied());
        <Cli as clap::Parser>::try_parse_from(argv)?.args.options()
    }

    #[test]
    fn layout_picks_the_joints_of_a_human36m_model_only() {
        assert_eq!(options_of(&[]).unwrap().dataset.name, "h36m");
        assert_eq!(options_of(&["--layout", "h36m-22"]).unwrap().dataset.name, "h36m");
        let o = options_of(&["--layout", "h36m-17"]).unwrap();
        assert_eq!((o.dataset.name, o.model_config().nodes, o.model_config().name.as_str()), ("h36m-17", 42, "tim-h36m17-10-25"));
        assert_eq!(options_of(&["--dataset", "cmu"]).unwrap().dataset.name, "cmu");
        let e = options_of(&["--dataset", "cmu", "--layout", "h36m-17"]).unwrap_err().to_string();
        assert!(e.contains("--layout") && e.contains("CMU-Mocap"), "{e}");
        assert!(options_of(&["--layout", "h36m-32"]).is_err());
    }

    #[test]
    fn a_batch_holds_two_sequences_or_more() {
        assert_eq!(parse_batch("16"), Ok(16));
        assert_eq!(parse_batch("2"), Ok(2));
        for bad in ["1", "0", "-2", "x"] {
            assert!(parse_batch(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn dropout_is_a_probability_below_one() {
        assert_eq!(parse_dropout("0.5"), Ok(0.5));
        assert_eq!(parse_dropout("0"), Ok(0.0));
        for bad in ["1", "-0.1", "NaN", "half"] {
            assert!(parse_dropout(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn checkpoint_minutes_become_the_same_interval_as_before() {
        assert_eq!(parse_minutes("5"), Ok(Duration::from_secs(300)));
        assert_eq!(parse_minutes("0.5"), Ok(Duration::from_secs_f64(0.5 * 60.0)));
        assert_eq!(parse_minutes("0"), Ok(Duration::ZERO));
        for bad in ["-1", "NaN", "inf", "1e300", "ten"] {
            assert!(parse_minutes(bad).is_err(), "{bad}");
        }
    }
}
