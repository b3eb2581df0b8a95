//! What `posecast serve` can be told: [`ServerOptions`] with its defaults and the one place
//! that checks them ([`ServerOptions::validate`], called by [`super::Server::new`], so no
//! server ever runs on options the flags would have refused), and [`ServerError`], why a
//! server could not be built.
//!
//! Each duration's range is defined once, as a [`DurationRange`] ([`MAX_DELAY`],
//! [`HEADER_READ_TIMEOUT`], ...): `validate` checks the options against it, and the flags of
//! `posecast serve` parse through it ([`DurationRange::parse`]), so both refuse the same
//! values with the same words.

use std::sync::Arc;
use std::time::Duration;

use axum::http::HeaderValue;

use super::demo;
use crate::pose::root::RootForecast;

#[derive(Clone, Debug)]
pub struct ServerOptions {
    /// Most sequences in one forward.
    pub max_batch: usize,
    /// Longest a queued sequence waits for others to share its forward.
    pub max_delay: Duration,
    /// Sequences that may wait for a forward; beyond that requests get 503 at once.
    pub queue: usize,
    pub max_body_bytes: usize,
    /// Most sequences in one request (larger ones get 422). May exceed `max_batch`: such a
    /// request is split across forwards.
    pub max_sequences: usize,
    /// When set, every route but the health checks needs it.
    pub api_key: Option<String>,
    /// The `--adapter` the server was started with, for `/v1/models`.
    pub requested_adapter: Option<String>,
    /// From a request head's first byte to its last, at most (see [`super::conn`]).
    pub header_read_timeout: Duration,
    /// From a handler's start until the whole body has arrived, at most (then 408).
    pub body_read_timeout: Duration,
    /// A connection with no request in a handler and no byte moving is closed after this.
    pub idle_timeout: Duration,
    /// Open connections at most; one more is answered 503 at once and closed.
    pub max_connections: usize,
    /// Streaming sessions (`GET /v1/stream`) open at most; one more upgrade is refused (503).
    pub max_sessions: usize,
    /// A session with no message from its client for this long is closed.
    pub session_idle_timeout: Duration,
    /// Messages a session may send per second (a one-second burst); more are refused.
    pub session_max_fps: f64,
    /// The windows the live page replays (`--demo-data`).
    pub demo: Option<Arc<demo::DemoSet>>,
    /// How world-frame requests forecast the root (`--root-forecast`): held, constant
    /// velocity (the default), or the learned map where it fits a model.
    pub root_forecast: Arc<RootForecast>,
    /// The smoothing of observed frames (ms, [`crate::pose::smooth`]) for requests that do not
    /// give `smoothing_ms` (`--smoothing-ms`); 0: none.
    pub smoothing_ms: f64,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            max_batch: 256,
            max_delay: Duration::from_millis(2),
            queue: 1024,
            max_body_bytes: 4 << 20,
            max_sequences: 256,
            api_key: None,
            requested_adapter: None,
            header_read_timeout: Duration::from_secs(10),
            body_read_timeout: Duration::from_secs(30),
            idle_timeout: Duration::from_secs(60),
            max_connections: 1024,
            max_sessions: 256,
            session_idle_timeout: Duration::from_secs(60),
            session_max_fps: 250.0,
            demo: None,
            root_forecast: Arc::new(RootForecast::ConstantVelocity),
            smoothing_ms: 0.0,
        }
    }
}

impl ServerOptions {
    /// A request's `smoothing_ms`: its own where it gives one, else the server's default
    /// (where that smooths at all).
    pub fn smoothing_for(&self, asked: Option<f64>) -> Option<f64> {
        asked.or((self.smoothing_ms > 0.0).then_some(self.smoothing_ms))
    }
}

/// The range a duration option must lie in, and the flag (and its unit) that sets it.
#[derive(Debug)]
pub struct DurationRange {
    pub flag: &'static str,
    /// Units of the flag's number per second: 1000 for `-ms` flags, 1 for `-s` ones.
    per_s: f64,
    /// Whether 0 is allowed (else the value must be above 0).
    zero_allowed: bool,
    /// The highest value, in the flag's unit.
    highest: f64,
}

/// `--max-delay-ms`: 0 to 10000 ms.
pub const MAX_DELAY: DurationRange = DurationRange { flag: "--max-delay-ms", per_s: 1e3, zero_allowed: true, highest: 10_000.0 };
/// `--header-read-timeout-s`, and each of the other read, idle and session timeouts: above
/// 0, at most a day.
pub const HEADER_READ_TIMEOUT: DurationRange = timeout_s("--header-read-timeout-s");
pub const BODY_READ_TIMEOUT: DurationRange = timeout_s("--body-read-timeout-s");
pub const IDLE_TIMEOUT: DurationRange = timeout_s("--idle-timeout-s");
pub const SESSION_IDLE_TIMEOUT: DurationRange = timeout_s("--session-idle-s");

const fn timeout_s(flag: &'static str) -> DurationRange {
    DurationRange { flag, per_s: 1.0, zero_allowed: false, highest: 86_400.0 }
}

impl DurationRange {
    /// A range of seconds (`-s` flags), from 0 (or, unless `zero_allowed`, above 0) to `highest`.
    pub const fn seconds(flag: &'static str, zero_allowed: bool, highest: f64) -> Self {
        DurationRange { flag, per_s: 1.0, zero_allowed, highest }
    }

    /// `v` (in the flag's unit) in range, else why not: "must be ...".
    fn check_number(&self, v: f64) -> Result<f64, String> {
        let fits = if self.zero_allowed { (0.0..=self.highest).contains(&v) } else { v > 0.0 && v <= self.highest };
        match (fits, self.zero_allowed) {
            (true, _) => Ok(v),
            (false, true) => Err(format!("must be between 0 and {}", self.highest)),
            (false, false) => Err(format!("must be above 0 and at most {}", self.highest)),
        }
    }

    /// A duration in range, else why not (without the flag's name: clap adds it).
    pub fn check(&self, d: Duration) -> Result<(), String> {
        self.check_number(d.as_secs_f64() * self.per_s).map(|_| ())
    }

    /// The flag's text as a duration in range.
    pub fn parse(&self, s: &str) -> Result<Duration, String> {
        let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
        self.check_number(v).map(|v| Duration::from_secs_f64(v / self.per_s))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("invalid server options: {0}")]
    Options(String),
    #[error("cannot start the batcher thread: {0}")]
    Thread(#[from] std::io::Error),
}

impl ServerOptions {
    /// Every option in its range, each failure naming the flag that sets it.
    pub fn validate(&self) -> Result<(), ServerError> {
        let fail = |m: String| Err(ServerError::Options(m));
        if self.max_batch == 0 || self.queue == 0 || self.max_sequences == 0 {
            return fail("--max-batch, --queue and --max-sequences must be at least 1".into());
        }
        if self.max_sequences > self.queue {
            return fail(format!(
                "--max-sequences {} exceeds --queue {}: such a request could never be queued",
                self.max_sequences, self.queue
            ));
        }
        if self.max_body_bytes < 64 {
            return fail("--max-body-bytes must be at least 64".into());
        }
        let durations = [
            (&MAX_DELAY, self.max_delay),
            (&HEADER_READ_TIMEOUT, self.header_read_timeout),
            (&BODY_READ_TIMEOUT, self.body_read_timeout),
            (&IDLE_TIMEOUT, self.idle_timeout),
            (&SESSION_IDLE_TIMEOUT, self.session_idle_timeout),
        ];
        for (range, value) in durations {
            range.check(value).map_err(|why| ServerError::Options(format!("{} {why}", range.flag)))?;
        }
        if self.max_connections == 0 {
            return fail("--max-connections must be at least 1".into());
        }
        if self.max_sessions == 0 || self.max_sessions > 65_536 {
            return fail("--max-sessions must be 1 to 65536".into());
        }
        if !(self.session_max_fps >= 1.0 && self.session_max_fps <= 10_000.0) {
            return fail("--session-max-fps must be 1 to 10000".into());
        }
        if !crate::pose::smooth::is_valid_sigma(self.smoothing_ms) {
            return fail(format!("--smoothing-ms must be 0 (none) to {}", crate::pose::smooth::MAX_SIGMA_MS));
        }
        if self.api_key.as_deref().is_some_and(|k| k.is_empty() || HeaderValue::from_str(k).is_err()) {
            return fail("--api-key must be non-empty visible ASCII".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The message of `opts`' validation failure.
    fn refusal(opts: ServerOptions) -> String {
        match opts.validate() {
            Err(e) => e.to_string(),
            Ok(()) => panic!("accepted {opts:?}"),
        }
    }

    #[test]
    fn the_defaults_are_valid() {
        ServerOptions::default().validate().unwrap();
    }

    #[test]
    fn each_option_out_of_range_is_refused_naming_its_flag() {
        let d = ServerOptions::default;
        let cases = [
            (ServerOptions { max_batch: 0, ..d() }, "--max-batch"),
            (ServerOptions { max_sequences: 2048, ..d() }, "--max-sequences 2048 exceeds --queue 1024"),
            (ServerOptions { max_delay: Duration::from_secs(11), ..d() }, "--max-delay-ms must be between 0 and 10000"),
            (ServerOptions { max_body_bytes: 63, ..d() }, "--max-body-bytes"),
            (ServerOptions { body_read_timeout: Duration::ZERO, ..d() }, "--body-read-timeout-s must be above 0 and at most 86400"),
            (ServerOptions { header_read_timeout: Duration::from_secs(86_401), ..d() }, "--header-read-timeout-s must be above 0"),
            (ServerOptions { idle_timeout: Duration::ZERO, ..d() }, "--idle-timeout-s must be above 0"),
            (ServerOptions { max_connections: 0, ..d() }, "--max-connections"),
            (ServerOptions { max_sessions: 65_537, ..d() }, "--max-sessions"),
            (ServerOptions { session_idle_timeout: Duration::ZERO, ..d() }, "--session-idle-s must be above 0 and at most 86400"),
            (ServerOptions { session_max_fps: f64::NAN, ..d() }, "--session-max-fps"),
            (ServerOptions { api_key: Some("two\nlines".into()), ..d() }, "--api-key"),
            (ServerOptions { smoothing_ms: -1.0, ..d() }, "--smoothing-ms must be 0 (none) to 500"),
            (ServerOptions { smoothing_ms: f64::INFINITY, ..d() }, "--smoothing-ms"),
        ];
        for (opts, flag) in cases {
            let message = refusal(opts);
            assert!(message.starts_with("invalid server options: ") && message.contains(flag), "{message} (expected {flag})");
        }
    }

    /// The flags parse through the same ranges as `validate` checks (`posecast serve`'s
    /// parsers are these).
    #[test]
    fn the_duration_ranges_parse_and_check_alike() {
        assert_eq!(MAX_DELAY.parse("2"), Ok(Duration::from_secs_f64(2.0 / 1e3)));
        assert_eq!(MAX_DELAY.parse("0"), Ok(Duration::ZERO));
        assert_eq!(MAX_DELAY.parse("10001").unwrap_err(), "must be between 0 and 10000");
        assert_eq!(MAX_DELAY.check(Duration::from_millis(10_001)).unwrap_err(), "must be between 0 and 10000");
        assert_eq!(IDLE_TIMEOUT.parse("0.5"), Ok(Duration::from_millis(500)));
        assert_eq!(IDLE_TIMEOUT.parse("86400"), Ok(Duration::from_secs(86_400)));
        for bad in ["0", "86400.5", "-3", "NaN", "inf"] {
            assert_eq!(BODY_READ_TIMEOUT.parse(bad).unwrap_err(), "must be above 0 and at most 86400", "{bad}");
        }
        assert_eq!(BODY_READ_TIMEOUT.check(Duration::ZERO).unwrap_err(), "must be above 0 and at most 86400");
        assert_eq!(HEADER_READ_TIMEOUT.parse("ten").unwrap_err(), "`ten` is not a number");
    }
}
