//! Loading a weight file for a command: onto the backend it asked for, and checked against
//! the data directory it will be scored on.

use std::path::Path;

use anyhow::{Context, Result};
use posecast::backend::{self, Backend, BackendKind};
use posecast::{forecast, ModelWeights};

/// Load `weights`, check that the server and `predict` can run the model, and open it on the
/// backend `kind` (a GPU adapter by a substring of its name).
pub fn load_backend(weights: &Path, kind: BackendKind, adapter: Option<&str>) -> Result<Box<dyn Backend>> {
    let w = ModelWeights::load(weights).with_context(|| format!("loading {}", weights.display()))?;
    forecast::check_model(&w.config).map_err(anyhow::Error::msg)?;
    let backend = backend::open(&w, kind, adapter)?;
    tracing::info!(backend = backend.kind().as_str(), device = %backend.device_name(), model = %w.config.name, "backend ready");
    Ok(backend)
}

/// Before scoring: warn when the weights learnt from a recording that repeats a test
/// recording of this data directory, or do not say what they learnt from.
pub fn warn_of_test_leaks(weights: &Path, data: &Path) -> Result<()> {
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
