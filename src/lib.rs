//! posecast: human motion forecasting with TIM-GCN (Lebailly et al., ACCV 2020).
//!
//! - [`data`]: Human3.6M files, forward kinematics, training windows and test protocols.
//! - [`config`], [`weights`]: the model's shapes and its safetensors weights.
//! - [`backend`]: the batched forward both backends implement; [`cpu`] is the reference,
//!   [`gpu`] the WGSL/wgpu backend; [`bench`]: throughput and latency of either.
//! - [`forecast`]: the request/response shared by `posecast predict` and the server; [`pose`]:
//!   the geometry of real poses (layouts, axes, resampling, canonical frame, bones, root motion).
//! - [`eval`]: the paper's MPJPE protocol; [`baseline`]: zero-velocity; [`render`]: pictures of
//!   a forecast on a test window (`posecast render`).
//! - `train` (feature `train`): the candle trainer.
//! - [`server`]: `posecast serve`, the HTTP server with dynamic batching; [`client`]: the
//!   tools that talk to a running one (`healthcheck`, `bench-http`, `bench-stream`).
//! - [`test_skips`]: how a test that cannot run here records its skip.
//!
//! Features (Cargo.toml) add the parts with heavy dependencies to the core (request parsing,
//! weights, data, pose geometry, evaluation: what the fuzz targets build): `cpu` ([`cpu`],
//! [`linalg`], [`backend::open`]), `gpu` ([`gpu`]), `server` ([`server`], [`client`]),
//! `render` ([`render::draw`]), `plot` ([`eval::plot`]), `train`, and `cli`: the binary, which
//! needs every part but `train` and has clap derive the option enums' flag values. Default is
//! `cli` and `train`. Where core code meets a part, a `cfg` at that one place decides:
//! [`backend::open`] without `gpu` answers a GPU request with [`BackendError::NoAdapter`].

pub mod backend;
pub mod baseline;
pub mod bench;
#[cfg(feature = "server")]
pub mod client;
pub mod config;
#[cfg(feature = "cpu")]
pub mod cpu;
pub mod data;
pub mod eval;
pub mod forecast;
#[cfg(feature = "gpu")]
pub mod gpu;
#[cfg(feature = "cpu")]
pub mod linalg;
pub mod pose;
pub mod render;
#[cfg(feature = "server")]
pub mod server;
pub mod test_skips;
#[cfg(feature = "train")]
pub mod train;
pub mod weights;

pub use backend::{Backend, BackendError, BackendKind, RunningKind};
pub use config::ModelConfig;
#[cfg(feature = "cpu")]
pub use cpu::CpuBackend;
#[cfg(feature = "gpu")]
pub use gpu::{GpuBackend, GpuOptions};
pub use weights::ModelWeights;
