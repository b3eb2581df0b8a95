//! The served models: [`Models`], built once by [`super::Server::with_models`] from one
//! backend per weight file, each [`Model`] with its own batcher (the queue, batch and delay
//! options apply to each) and its metrics, labelled by its name. Handlers never hold a
//! model of their own: they ask the registry which model a request goes to ([`Models::pick`])
//! or which one a path names ([`Models::get`]).
//!
//! **Which model answers a request** (`POST /predict`, the streaming config; the Open
//! Inference Protocol names it in its path):
//! 1. the request's `model`, by name; a name not served is 422 `unknown_model`, listing every
//!    served name;
//! 2. else the first model, in the order served (the default first), that takes the frames'
//!    layout (the request's `layout`, else the one the first frame's width gives; the one
//!    judge is [`forecast::check_layout`]) and the request's options, `horizon_ms` among them
//!    ([`forecast::check_options`]: its horizon covers the one asked for);
//! 3. else the first model, whose own error for the request is the answer (a server with only
//!    a 22-joint model answers 51-value frames with 422 `layout_needs_model`, as it always has).

use std::sync::Arc;

use super::batcher::{Batcher, BatcherOptions, Fallback, IncomingGuard};
use super::metrics::{Metrics, ModelMetrics};
use super::options::{ServerError, ServerOptions};
use crate::backend::Backend;
use crate::config::ModelConfig;
use crate::forecast::{self, ForecastRequest, Layout, RawFrame, RequestError};

/// What a server is built from for one model: its backend, and the backend to switch to
/// after a device failure (the CPU, for a GPU backend).
pub struct ModelBackend {
    pub backend: Box<dyn Backend>,
    pub fallback: Option<Fallback>,
}

/// One served model: its config, and its batcher (which records the model's metrics,
/// labelled with its name).
pub struct Model {
    pub(super) config: ModelConfig,
    pub(super) batcher: Batcher,
}

impl Model {
    pub(super) fn name(&self) -> &str {
        &self.config.name
    }
}

/// Every served model, the default first; never empty, names unique.
pub(super) struct Models {
    list: Vec<Arc<Model>>,
}

impl Models {
    /// A batcher per backend, in this order; refuses no backend and two of one name.
    pub(super) fn start(backends: Vec<ModelBackend>, opts: &ServerOptions, metrics: &Arc<Metrics>) -> Result<Self, ServerError> {
        if backends.is_empty() {
            return Err(ServerError::Options("no model to serve".into()));
        }
        for (i, b) in backends.iter().enumerate() {
            let name = &b.backend.config().name;
            if backends[..i].iter().any(|other| other.backend.config().name == *name) {
                return Err(ServerError::Options(format!("two models named `{name}`: each served model needs its own name")));
            }
        }
        let batcher_opts = BatcherOptions { max_batch: opts.max_batch, max_delay: opts.max_delay, queue_capacity: opts.queue };
        let mut list = Vec::with_capacity(backends.len());
        for ModelBackend { backend, fallback } in backends {
            let config = backend.config().clone();
            let model_metrics = Arc::new(ModelMetrics::new(metrics, &config, opts.queue));
            let batcher = Batcher::start(backend, fallback, batcher_opts.clone(), model_metrics)?;
            list.push(Arc::new(Model { config, batcher }));
        }
        Ok(Models { list })
    }

    /// The first model: the default.
    pub(super) fn default_model(&self) -> &Arc<Model> {
        &self.list[0]
    }

    pub(super) fn iter(&self) -> impl Iterator<Item = &Arc<Model>> {
        self.list.iter()
    }

    pub(super) fn get(&self, name: &str) -> Option<&Arc<Model>> {
        self.list.iter().find(|m| m.name() == name)
    }

    /// Every name served, in order, for error messages.
    pub(super) fn names(&self) -> String {
        self.list.iter().map(|m| format!("`{}`", m.name())).collect::<Vec<_>>().join(", ")
    }

    /// Ready once every model's warm-up forecast succeeded (`/readyz`).
    pub(super) fn all_ready(&self) -> bool {
        self.list.iter().all(|m| m.batcher.is_ready())
    }

    pub(super) fn any_ready(&self) -> bool {
        self.list.iter().any(|m| m.batcher.is_ready())
    }

    /// Mark a request as on its way to every model's batcher, until it is known which one it
    /// goes to ([`Incoming::keep`]).
    pub(super) fn incoming(&self) -> Incoming {
        Incoming(self.list.iter().map(|m| (m.clone(), m.batcher.incoming())).collect())
    }

    /// The model that answers `req`, by the rule of the module docs.
    pub(super) fn pick(&self, req: &ForecastRequest) -> Result<&Arc<Model>, RequestError> {
        let first_frame = req.frames.as_ref().and_then(|f| f.first()).or_else(|| req.sequences.as_ref()?.first()?.first());
        self.pick_for(req, req.layout.or_else(|| first_frame.and_then(layout_of_width)))
    }

    /// [`Models::pick`] for frames of `layout` (`None`: not known yet), the options of `req`.
    pub(super) fn pick_for(&self, req: &ForecastRequest, layout: Option<Layout>) -> Result<&Arc<Model>, RequestError> {
        if let Some(name) = &req.model {
            return self.get(name).ok_or_else(|| RequestError::UnknownModel { found: name.clone(), available: self.names() });
        }
        let takes = |m: &&Arc<Model>| {
            layout.is_none_or(|l| forecast::check_layout(l, &m.config).is_ok()) && forecast::check_options(req, &m.config).is_ok()
        };
        Ok(self.list.iter().find(takes).unwrap_or(self.default_model()))
    }
}

/// The layout a frame's width gives (a `null` stands for a joint's three values).
fn layout_of_width(frame: &RawFrame) -> Option<Layout> {
    Layout::from_width(frame.iter().map(|v| if v.is_some() { 1 } else { 3 }).sum())
}

/// A request on its way to the batchers of the models (see [`Models::incoming`]) while it
/// lives.
pub(super) struct Incoming(Vec<(Arc<Model>, IncomingGuard)>);

impl Incoming {
    /// On its way to `model`'s batcher only.
    pub(super) fn keep(mut self, model: &Arc<Model>) -> Incoming {
        self.0.retain(|(m, _)| Arc::ptr_eq(m, model));
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CpuBackend, ModelWeights};

    fn models(configs: &[ModelConfig]) -> Models {
        let backends = configs
            .iter()
            .enumerate()
            .map(|(i, c)| ModelBackend { backend: Box::new(CpuBackend::new(&ModelWeights::random(c, i as u32 + 1))), fallback: None })
            .collect();
        match Models::start(backends, &ServerOptions::default(), &Arc::new(Metrics::new())) {
            Ok(m) => m,
            Err(e) => panic!("{e}"),
        }
    }

    fn request(v: serde_json::Value) -> ForecastRequest {
        serde_json::from_value(v).unwrap()
    }

    fn named(mut c: ModelConfig, name: &str) -> ModelConfig {
        c.name = name.into();
        c
    }

    #[test]
    fn the_name_then_the_layout_and_horizon_then_the_first_model_answers() {
        let (short, long) = (named(ModelConfig::paper(10, 10), "short"), named(ModelConfig::paper(10, 25), "long"));
        let m = models(&[short, long]);
        let pick = |v: serde_json::Value| m.pick(&request(v)).map(|m| m.name().to_string());
        let frames = vec![vec![1.0; 66]; 10];
        assert_eq!(pick(serde_json::json!({ "frames": frames, "model": "long", "horizon_ms": 40 })), Ok("long".into()));
        assert_eq!(pick(serde_json::json!({ "frames": frames, "horizon_ms": 400 })), Ok("short".into()));
        assert_eq!(pick(serde_json::json!({ "frames": frames, "horizon_ms": 1000 })), Ok("long".into()));
        assert_eq!(pick(serde_json::json!({ "frames": frames })), Ok("short".into()));
        // No model takes it: the first model's error will answer.
        assert_eq!(pick(serde_json::json!({ "frames": frames, "horizon_ms": 2000 })), Ok("short".into()));
        assert_eq!(pick(serde_json::json!({ "frames": vec![vec![1.0; 51]; 10] })), Ok("short".into()));
        let unknown = pick(serde_json::json!({ "frames": frames, "model": "other" })).unwrap_err();
        assert_eq!(unknown.to_string(), "model `other` is not served here; available: `short`, `long`");
        for model in m.iter() {
            model.batcher.close();
        }
    }

    #[test]
    fn no_model_or_two_of_one_name_is_refused() {
        let none = Models::start(Vec::new(), &ServerOptions::default(), &Arc::new(Metrics::new()));
        assert!(none.is_err_and(|e| e.to_string().contains("no model")));
        let c = ModelConfig::paper(10, 25);
        let backend = || ModelBackend { backend: Box::new(CpuBackend::new(&ModelWeights::random(&c, 1))), fallback: None };
        let two = Models::start(vec![backend(), backend()], &ServerOptions::default(), &Arc::new(Metrics::new()));
        assert!(two.is_err_and(|e| e.to_string().contains("two models named `tim-h36m-10-25`")));
    }
}
