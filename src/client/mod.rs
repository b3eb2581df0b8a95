//! The HTTP clients of a running posecast server: the tools that talk to one from outside.
//!
//! - [`http`]: a small HTTP/1.1 client on hyper's connection API ([`HttpUrl`], [`Connection`],
//!   [`HttpResponse`]); the tools below and the server tests use it.
//! - [`healthcheck`]: `posecast healthcheck`, one `GET` that must answer 200.
//! - [`bench_http`]: `posecast bench-http`, closed-loop load on `POST /predict`.
//! - [`bench_stream`]: `posecast bench-stream`, streaming sessions on `GET /v1/stream`.
//! - [`load`]: what the two load generators share (option checks, readiness, `/metrics`
//!   sums, percentiles).
//!
//! Nothing here is part of the server: it only reaches the server over a socket. Load goes
//! to loopback addresses only.

pub mod bench_http;
pub mod bench_stream;
pub mod healthcheck;
pub mod http;
pub mod load;

pub use http::{Connection, HttpResponse, HttpUrl};
