//! What `posecast serve` can be told: [`ServerOptions`] with its defaults and the one place
//! that checks them ([`ServerOptions::validate`], called by [`super::Server::new`], so no
//! server ever runs on options the flags would have refused), and [`ServerError`], why a
//! server could not be built.

use std::sync::Arc;
use std::time::Duration;

use axum::http::HeaderValue;

use super::demo;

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
        }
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
        if self.max_delay > Duration::from_secs(10) {
            return fail("--max-delay-ms must be at most 10000".into());
        }
        if self.max_body_bytes < 64 {
            return fail("--max-body-bytes must be at least 64".into());
        }
        let timeouts = [self.header_read_timeout, self.body_read_timeout, self.idle_timeout];
        if timeouts.iter().any(|t| t.is_zero() || *t > Duration::from_secs(86_400)) {
            return fail("--header-read-timeout-s, --body-read-timeout-s and --idle-timeout-s must be above 0 and at most 86400".into());
        }
        if self.max_connections == 0 {
            return fail("--max-connections must be at least 1".into());
        }
        if self.max_sessions == 0 || self.max_sessions > 65_536 {
            return fail("--max-sessions must be 1 to 65536".into());
        }
        if self.session_idle_timeout.is_zero() || self.session_idle_timeout > Duration::from_secs(86_400) {
            return fail("--session-idle-s must be above 0 and at most 86400".into());
        }
        if !(self.session_max_fps >= 1.0 && self.session_max_fps <= 10_000.0) {
            return fail("--session-max-fps must be 1 to 10000".into());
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
            (ServerOptions { max_delay: Duration::from_secs(11), ..d() }, "--max-delay-ms"),
            (ServerOptions { max_body_bytes: 63, ..d() }, "--max-body-bytes"),
            (ServerOptions { body_read_timeout: Duration::ZERO, ..d() }, "--body-read-timeout-s"),
            (ServerOptions { max_connections: 0, ..d() }, "--max-connections"),
            (ServerOptions { max_sessions: 65_537, ..d() }, "--max-sessions"),
            (ServerOptions { session_idle_timeout: Duration::ZERO, ..d() }, "--session-idle-s"),
            (ServerOptions { session_max_fps: f64::NAN, ..d() }, "--session-max-fps"),
            (ServerOptions { api_key: Some("two\nlines".into()), ..d() }, "--api-key"),
        ];
        for (opts, flag) in cases {
            let message = refusal(opts);
            assert!(message.starts_with("invalid server options: ") && message.contains(flag), "{message} (expected {flag})");
        }
    }
}
