//! Streaming sessions (`GET /v1/stream`), against real servers on ephemeral 127.0.0.1 ports
//! started in-process (random weights, CPU backend), with the tokio-tungstenite client.

mod common;

use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use common::{assert_close, Gate, TestServer};
use futures_util::{SinkExt, StreamExt};
use posecast::backend::{Backend, BackendError, RunningKind};
use posecast::config::ModelConfig;
use posecast::server::models::ModelBackend;
use posecast::server::ServerOptions;
use posecast::{CpuBackend, ModelWeights};
use serde_json::{json, Value};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

fn weights() -> &'static ModelWeights {
    static W: OnceLock<ModelWeights> = OnceLock::new();
    W.get_or_init(|| ModelWeights::random(&ModelConfig::paper(10, 25), 1))
}

impl TestServer {
    async fn cpu(opts: ServerOptions) -> Self {
        Self::start(Box::new(CpuBackend::new(weights())), None, opts, true).await
    }

    fn ws_url(&self) -> String {
        format!("ws://{}/v1/stream", self.addr())
    }

    async fn post(&self, body: &Value) -> Value {
        let r = self.conn().await.post_json("/predict", &[], body.to_string()).await.unwrap();
        assert_eq!(r.status, 200, "{}", r.text());
        r.json().unwrap()
    }

    async fn connect(&self) -> Ws {
        tokio_tungstenite::connect_async(self.ws_url()).await.expect("the upgrade succeeds").0
    }

    /// A session with `config` accepted.
    async fn session(&self, config: Value) -> Ws {
        let mut ws = self.connect().await;
        send(&mut ws, &config).await;
        let ready = next_json(&mut ws).await;
        assert!(ready["ready"].is_object(), "{ready}");
        ws
    }
}

fn opts() -> ServerOptions {
    ServerOptions { max_batch: 64, max_delay: Duration::from_millis(2), queue: 256, max_sequences: 16, ..Default::default() }
}

async fn send(ws: &mut Ws, v: &Value) {
    ws.send(Message::text(v.to_string())).await.unwrap();
}

/// The next text message as JSON, within 10 s.
async fn next_json(ws: &mut Ws) -> Value {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("a message within 10 s");
        match m.expect("the session is open").expect("a message") {
            Message::Text(t) => return serde_json::from_str(t.as_str()).unwrap(),
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("expected a text message, got {other:?}"),
        }
    }
}

/// The next message, which must be a close frame; its code.
async fn next_close(ws: &mut Ws, within: Duration) -> CloseCode {
    loop {
        let m = tokio::time::timeout(within, ws.next()).await.expect("a message in time");
        match m {
            Some(Ok(Message::Close(Some(c)))) => return c.code,
            Some(Ok(Message::Text(t))) => panic!("expected a close frame, got {t}"),
            Some(Ok(_)) => continue,
            other => panic!("expected a close frame, got {other:?}"),
        }
    }
}

fn error_code(v: &Value) -> &str {
    assert!(v["error"]["message"].as_str().is_some_and(|m| !m.is_empty()), "{v}");
    v["error"]["code"].as_str().unwrap_or_else(|| panic!("not an error: {v}"))
}

/// `frames` frames of 66 values, a smooth mm-like walk from `seed`.
fn walk(seed: u32, frames: usize) -> Vec<Vec<f64>> {
    let mut mt = rand_mt::Mt::new(seed);
    let mut u = || (mt.next_u32() as f64 / u32::MAX as f64 - 0.5) * 1000.0;
    let start: Vec<f64> = (0..66).map(|_| u()).collect();
    let vel: Vec<f64> = (0..66).map(|_| u() * 0.02).collect();
    (0..frames).map(|t| start.iter().zip(&vel).map(|(s, v)| s + v * t as f64 + u() * 0.01).collect()).collect()
}

fn frame_msg(t: f64, frame: &[f64]) -> Value {
    json!({ "t_ms": t, "frame": frame })
}

/// A metric's value, 0 when the server has not exported it yet.
fn sample(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    common::metric_sample(text, name, labels).unwrap_or(0.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_forecasts_what_post_predict_answers_for_the_same_frames() {
    let s = TestServer::cpu(opts()).await;
    // 30 fps timestamps (resampled to the model's 25), metres, camera axes, a shorter horizon.
    let config = json!({ "coordinates": { "units": "m", "up": "-y" }, "horizon_ms": 400, "output_fps": 30 });
    let mut ws = s.session(config.clone()).await;
    let frames: Vec<Vec<f64>> = walk(3, 20).into_iter().map(|f| f.iter().map(|v| v / 1000.0).collect()).collect();
    let times: Vec<f64> = (0..frames.len()).map(|k| 1000.0 + k as f64 * 1000.0 / 30.0).collect();
    // 360 ms of history at 30 fps is 12 frames (the 12th at +366.7 ms).
    let first_due = 11;
    let mut forecasts = 0;
    for k in 0..frames.len() {
        send(&mut ws, &frame_msg(times[k], &frames[k])).await;
        if k < first_due {
            continue;
        }
        let got = next_json(&mut ws).await;
        // `t_ms` comes back as sent, up to the last bit of a float read from JSON.
        assert!((got["t_ms"].as_f64().unwrap() - times[k]).abs() < 1e-9, "{got}");
        let mut body = config.clone();
        body["frames"] = json!(frames[..=k]);
        body["timestamps_ms"] = json!(times[..=k]);
        let want = s.post(&body).await;
        assert_close(&got["forecast"], &want, 1e-5, &format!("frame {k}"));
        forecasts += 1;
    }
    assert_eq!(forecasts, frames.len() - first_due);
    let m = s.metrics().await;
    assert_eq!(sample(&m, "posecast_stream_frames_total", &[]), frames.len() as f64);
    assert_eq!(sample(&m, "posecast_stream_forecasts_total", &[]), forecasts as f64);
    assert_eq!(sample(&m, "posecast_stream_sessions_open", &[]), 1.0);
    ws.close(None).await.unwrap();
    s.stop().await;
}

/// Smoothing (the config's `smoothing_ms`, else the server's `--smoothing-ms`): the session
/// keeps as much history before the model's 360 ms as the fit reaches (3 sigma), says so in
/// `history_ms`, and answers what `POST /predict` answers for every frame sent with the same
/// smoothing; a config's 0 turns the server's off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_smoothed_session_keeps_the_history_the_fit_needs_and_answers_as_post_predict() {
    let frames = walk(11, 36);
    let times: Vec<f64> = (0..frames.len()).map(|k| 500.0 + k as f64 * 1000.0 / 30.0).collect();
    for (server_ms, config, smoothing_ms) in
        [(0.0, json!({ "smoothing_ms": 40 }), 40.0), (40.0, json!({}), 40.0), (40.0, json!({ "smoothing_ms": 0 }), 0.0)]
    {
        let s = TestServer::cpu(ServerOptions { smoothing_ms: server_ms, ..opts() }).await;
        let mut ws = s.connect().await;
        send(&mut ws, &config).await;
        let ready = next_json(&mut ws).await;
        assert_eq!(ready["ready"]["history_ms"].as_f64(), Some(360.0 + 3.0 * smoothing_ms), "{config}: {ready}");
        // Forecasts from the 12th frame on (360 ms at 30 fps); compared from the 20th, where
        // the 480 ms a smoothed session keeps are full and older frames have left it.
        for k in 0..frames.len() {
            send(&mut ws, &frame_msg(times[k], &frames[k])).await;
            if k < 11 {
                continue;
            }
            let got = next_json(&mut ws).await;
            if k < 20 {
                continue;
            }
            let body = json!({ "frames": frames[..=k], "timestamps_ms": times[..=k], "smoothing_ms": smoothing_ms });
            let want = s.post(&body).await;
            assert_close(&got["forecast"], &want, 1e-5, &format!("{config}, frame {k}"));
            if smoothing_ms > 0.0 {
                let unsmoothed = s.post(&json!({ "frames": frames[..=k], "timestamps_ms": times[..=k], "smoothing_ms": 0 })).await;
                assert_ne!(want["frames"], unsmoothed["frames"], "smoothing changed nothing at frame {k}");
            }
        }
        ws.close(None).await.unwrap();
        s.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_nth_frame_and_on_request() {
    let s = TestServer::cpu(opts()).await;
    let frames = walk(5, 24);
    let t = |k: usize| k as f64 * 40.0;
    // Every 3rd frame, counted from the config, once 10 frames (360 ms at 25 fps) are in.
    let mut ws = s.session(json!({ "every": 3 })).await;
    let due: Vec<usize> = (0..frames.len()).filter(|k| (k + 1) % 3 == 0 && *k >= 9).collect();
    assert_eq!(due, vec![11, 14, 17, 20, 23]);
    for (k, f) in frames.iter().enumerate() {
        send(&mut ws, &frame_msg(t(k), f)).await;
        if due.contains(&k) {
            // Nothing for the frames between: the next message is this frame's forecast.
            let got = next_json(&mut ws).await;
            assert_eq!(got["t_ms"].as_f64(), Some(t(k)), "{got}");
            assert_eq!(got["forecast"]["frames"].as_array().map(Vec::len), Some(25));
        }
    }
    ws.close(None).await.unwrap();

    // Only when asked; too early is an error naming what is missing.
    let mut ws = s.session(json!({ "on_request": true, "fps": 25 })).await;
    for (k, f) in frames[..5].iter().enumerate() {
        send(&mut ws, &frame_msg(t(k), f)).await;
    }
    send(&mut ws, &json!({ "type": "forecast_now" })).await;
    let early = next_json(&mut ws).await;
    assert_eq!(error_code(&early), "too_few_frames", "{early}");
    for (k, f) in frames.iter().enumerate().skip(5) {
        send(&mut ws, &frame_msg(t(k), f)).await;
    }
    send(&mut ws, &json!({ "type": "forecast_now" })).await;
    let got = next_json(&mut ws).await;
    assert_eq!(got["t_ms"].as_f64(), Some(t(frames.len() - 1)), "{got}");
    let want = s.post(&json!({ "fps": 25, "frames": frames[frames.len() - 10..] })).await;
    assert_close(&got["forecast"], &want, 1e-5, "forecast_now");
    ws.close(None).await.unwrap();
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_message_gets_an_error_and_the_session_goes_on() {
    let s = TestServer::cpu(opts()).await;
    let mut ws = s.connect().await;
    let config_errors = [
        (json!({ "every": 0 }), "invalid_config"),
        (json!({ "every": 2, "on_request": true }), "invalid_config"),
        (json!({ "frames": [] }), "invalid_config"),
        (json!({ "horizon_ms": 50 }), "bad_horizon"),
        (json!({ "fps": -1 }), "bad_fps"),
        (json!({ "smoothing_ms": 900 }), "bad_smoothing"),
        (json!({ "layout": "h36m-17" }), "layout_needs_model"),
        (json!({ "model": "other" }), "unknown_model"),
    ];
    for (config, code) in config_errors {
        send(&mut ws, &config).await;
        let e = next_json(&mut ws).await;
        assert_eq!(error_code(&e), code, "{config}: {e}");
    }
    send(&mut ws, &json!({})).await;
    assert!(next_json(&mut ws).await["ready"].is_object());
    let frames = walk(7, 12);
    let mut wide = frames[0].clone();
    wide[3] = 1e39;
    let bad: Vec<(Message, &str)> = vec![
        (Message::text("{not json"), "invalid_message"),
        (Message::binary(vec![1u8, 2, 3]), "invalid_message"),
        (Message::text(json!({ "type": "nope" }).to_string()), "invalid_message"),
        (Message::text(json!({ "t_ms": 0, "frame": [1, 2, 3] }).to_string()), "bad_frame_width"),
        (Message::text(json!({ "t_ms": 0, "frame": wide }).to_string()), "non_finite_value"),
        (Message::text(json!({ "frame": frames[0] }).to_string()), "invalid_message"),
    ];
    for (msg, code) in bad {
        ws.send(msg.clone()).await.unwrap();
        let e = next_json(&mut ws).await;
        assert_eq!(error_code(&e), code, "{msg:?}: {e}");
    }
    // Frames: the session still takes them, and refuses one out of order.
    for (k, f) in frames.iter().enumerate().take(5) {
        send(&mut ws, &frame_msg(k as f64 * 40.0, f)).await;
    }
    send(&mut ws, &frame_msg(40.0, &frames[5])).await;
    let e = next_json(&mut ws).await;
    assert_eq!(error_code(&e), "bad_timestamps", "{e}");
    assert_eq!(e["error"]["t_ms"].as_f64(), Some(40.0));
    // A 96-value frame where the session's layout is 66.
    send(&mut ws, &frame_msg(200.0, &vec![0.0; 96])).await;
    assert_eq!(error_code(&next_json(&mut ws).await), "bad_frame_width");
    for (k, f) in frames.iter().enumerate().skip(5).take(5) {
        send(&mut ws, &frame_msg(k as f64 * 40.0, f)).await;
    }
    // The 10th good frame completes the history: a forecast, and one for the next.
    let got = next_json(&mut ws).await;
    assert_eq!(got["t_ms"].as_f64(), Some(9.0 * 40.0), "{got}");
    send(&mut ws, &frame_msg(400.0, &frames[10])).await;
    let got = next_json(&mut ws).await;
    assert_eq!(got["t_ms"].as_f64(), Some(10.0 * 40.0), "{got}");
    let m = s.metrics().await;
    assert_eq!(sample(&m, "posecast_stream_errors_total", &[("code", "invalid_message")]), 4.0);
    ws.close(None).await.unwrap();
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_max_sessions_the_upgrade_is_refused_with_503() {
    let s = TestServer::cpu(ServerOptions { max_sessions: 2, ..opts() }).await;
    let a = s.session(json!({})).await;
    let _b = s.session(json!({})).await;
    let upgrade = [
        ("connection", "upgrade"),
        ("upgrade", "websocket"),
        ("sec-websocket-version", "13"),
        ("sec-websocket-key", "dGhlIHNhbXBsZSBub25jZQ=="),
    ];
    let r = s.conn().await.get("/v1/stream", &upgrade).await.unwrap();
    assert_eq!(r.status, 503);
    let v = r.json().unwrap();
    assert_eq!(error_code(&v), "too_many_sessions");
    assert!(r.headers.get("retry-after").is_some());
    match tokio_tungstenite::connect_async(s.ws_url()).await {
        Err(WsError::Http(resp)) => assert_eq!(resp.status(), 503),
        other => panic!("expected a 503, got {:?}", other.map(|_| ())),
    }
    // A plain GET is told what the endpoint needs.
    let plain = s.conn().await.get("/v1/stream", &[]).await.unwrap();
    assert_eq!(plain.status, 426);
    assert_eq!(error_code(&plain.json().unwrap()), "upgrade_required");
    // One closed makes room for another.
    drop(a);
    let mut opened = None;
    for _ in 0..100 {
        if let Ok((mut ws, _)) = tokio_tungstenite::connect_async(s.ws_url()).await {
            send(&mut ws, &json!({})).await;
            assert!(next_json(&mut ws).await["ready"].is_object());
            opened = Some(ws);
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(opened.is_some(), "no session could open after one closed");
    let m = s.metrics().await;
    assert_eq!(sample(&m, "posecast_stream_sessions_open", &[]), 2.0);
    // The two refusals above, and any while the closed session was being noticed.
    assert!(sample(&m, "posecast_stream_sessions_closed_total", &[("reason", "too_many_sessions")]) >= 2.0);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_session_is_closed() {
    let s = TestServer::cpu(ServerOptions { session_idle_timeout: Duration::from_millis(300), ..opts() }).await;
    let mut ws = s.session(json!({})).await;
    let started = std::time::Instant::now();
    assert_eq!(next_close(&mut ws, Duration::from_secs(5)).await, CloseCode::Normal);
    assert!(started.elapsed() >= Duration::from_millis(250), "{:?}", started.elapsed());
    // Messages keep a session open past the idle time.
    let mut ws = s.session(json!({})).await;
    for k in 0..8 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        send(&mut ws, &frame_msg(k as f64 * 40.0, &walk(1, 1)[0])).await;
    }
    assert_eq!(next_close(&mut ws, Duration::from_secs(5)).await, CloseCode::Normal);
    let m = s.metrics().await;
    assert_eq!(sample(&m, "posecast_stream_sessions_closed_total", &[("reason", "idle_timeout")]), 2.0);
    assert_eq!(sample(&m, "posecast_stream_frames_total", &[]), 8.0);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_consumer_gets_the_newest_forecast_and_the_rest_are_dropped_and_counted() {
    let s = TestServer::cpu(ServerOptions { session_max_fps: 10_000.0, ..opts() }).await;
    // A client with a small receive buffer that reads nothing while it sends.
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let stream = socket.connect(s.addr()).await.unwrap();
    let request = s.ws_url().into_client_request().unwrap();
    let (mut ws, _) = tokio_tungstenite::client_async(request, MaybeTlsStream::Plain(stream)).await.unwrap();
    send(&mut ws, &json!({})).await;
    assert!(next_json(&mut ws).await["ready"].is_object());
    let frames = walk(9, 64);
    let superseded = |m: &str| sample(m, "posecast_stream_forecasts_dropped_total", &[("reason", "superseded")]);
    // Until the socket is full and forecasts start being superseded (bounded in time)...
    let mut k = 0usize;
    let started = std::time::Instant::now();
    while superseded(&s.metrics().await) == 0.0 {
        assert!(started.elapsed() < Duration::from_secs(60), "nothing superseded after {k} frames");
        for _ in 0..32 {
            send(&mut ws, &frame_msg(k as f64 * 40.0, &frames[k % 64])).await;
            k += 1;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // ...then 400 more frames, none of whose forecasts can be queued for this client.
    let more = 400;
    for _ in 0..more {
        send(&mut ws, &frame_msg(k as f64 * 40.0, &frames[k % 64])).await;
        k += 1;
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let sent = k;
    // Let the forecasts in flight finish (nothing queued, no forward for 300 ms), then one
    // last frame: its forecast is the newest.
    let mut forwards = -1.0;
    loop {
        let m = s.metrics().await;
        let now = sample(&m, "posecast_batch_size_count", &[]);
        if sample(&m, "posecast_queue_depth", &[]) == 0.0 && now == forwards {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(120), "the forwards never settled");
        forwards = now;
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let last = sent as f64 * 40.0;
    send(&mut ws, &frame_msg(last, &frames[0])).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut received = Vec::new();
    while let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_secs(2), ws.next()).await {
        if let Message::Text(t) = m {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            assert!(v.get("error").is_none(), "{v}");
            received.push(v["t_ms"].as_f64().unwrap());
        }
    }
    let due = (sent + 1 - 9) as f64;
    let m = s.metrics().await;
    let superseded = superseded(&m);
    let in_flight = sample(&m, "posecast_stream_forecasts_dropped_total", &[("reason", "in_flight")]);
    assert_eq!(received.last(), Some(&last), "the newest forecast comes last");
    assert!(received.windows(2).all(|w| w[0] < w[1]), "forecasts in order");
    // At most one of the last frames' forecasts (the one in the slot) was kept.
    let before_more = (sent - more - 9) as f64;
    assert!(
        received.len() as f64 <= before_more + 2.0,
        "{} forecasts received of {due}; {before_more} were due before the last {more} frames",
        received.len()
    );
    // Every due frame is accounted for: sent, superseded, or replaced while it waited for the
    // forecast in flight.
    assert_eq!(received.len() as f64 + superseded + in_flight, due);
    assert_eq!(sample(&m, "posecast_stream_forecasts_total", &[]), received.len() as f64);
    ws.close(None).await.unwrap();
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_key_applies_to_the_upgrade() {
    let s = TestServer::cpu(ServerOptions { api_key: Some("s3cret".into()), ..opts() }).await;
    match tokio_tungstenite::connect_async(s.ws_url()).await {
        Err(WsError::Http(resp)) => assert_eq!(resp.status(), 401),
        other => panic!("expected a 401, got {:?}", other.map(|_| ())),
    }
    let mut wrong = s.ws_url().into_client_request().unwrap();
    wrong.headers_mut().insert("authorization", "Bearer nope".parse().unwrap());
    assert!(matches!(tokio_tungstenite::connect_async(wrong).await, Err(WsError::Http(r)) if r.status() == 401));
    let mut right = s.ws_url().into_client_request().unwrap();
    right.headers_mut().insert("x-api-key", "s3cret".parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(right).await.unwrap();
    send(&mut ws, &json!({})).await;
    assert!(next_json(&mut ws).await["ready"].is_object());
    ws.close(None).await.unwrap();
    s.stop().await;
}

/// Close the gate, send the due frame `frame` at `t_ms`, and wait (up to 5 s) until its forward
/// reaches the gate. Returns the gate's count from before, for the caller to check.
async fn hold_at_gate(gate: &Gate, ws: &mut Ws, t_ms: f64, frame: &[f64]) -> usize {
    gate.set(true);
    let entered = gate.entered.load(Ordering::SeqCst);
    send(ws, &frame_msg(t_ms, frame)).await;
    for _ in 0..500 {
        if gate.entered.load(Ordering::SeqCst) > entered {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    entered
}

struct Gated {
    inner: CpuBackend,
    gate: Arc<Gate>,
}

impl Backend for Gated {
    fn kind(&self) -> RunningKind {
        RunningKind::Cpu
    }
    fn device_name(&self) -> String {
        "gated cpu".into()
    }
    fn config(&self) -> &ModelConfig {
        self.inner.config()
    }
    fn forward_batch(&self, input: &[f32], batch: usize) -> Result<Vec<f32>, BackendError> {
        self.gate.pass();
        self.inner.forward(input, batch)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_sends_the_forecasts_in_flight_then_close_frames() {
    let gate = Arc::new(Gate::default());
    let backend = Gated { inner: CpuBackend::new(weights()), gate: gate.clone() };
    let mut s = TestServer::start(Box::new(backend), None, opts(), true).await;
    let mut a = s.session(json!({})).await;
    let mut b = s.session(json!({})).await;
    let frames = walk(11, 10);
    for (k, f) in frames.iter().take(9).enumerate() {
        send(&mut a, &frame_msg(k as f64 * 40.0, f)).await;
    }
    // The 10th frame's forward is held at the gate while the server is told to stop.
    let entered = hold_at_gate(&gate, &mut a, 360.0, &frames[9]).await;
    assert!(gate.entered.load(Ordering::SeqCst) > entered, "the forward never started");
    s.request_stop();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(!s.is_finished(), "the server stopped with a forecast in flight");
    gate.set(false);
    let got = next_json(&mut a).await;
    assert_eq!(got["t_ms"].as_f64(), Some(360.0), "{got}");
    assert_eq!(next_close(&mut a, Duration::from_secs(5)).await, CloseCode::Away);
    assert_eq!(next_close(&mut b, Duration::from_secs(5)).await, CloseCode::Away);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_has_one_forecast_in_flight_and_only_its_newest_due_frame_waits() {
    let gate = Arc::new(Gate::default());
    let backend = Gated { inner: CpuBackend::new(weights()), gate: gate.clone() };
    let s = TestServer::start(Box::new(backend), None, opts(), true).await;
    let mut ws = s.session(json!({})).await;
    let frames = walk(13, 30);
    for (k, f) in frames.iter().take(9).enumerate() {
        send(&mut ws, &frame_msg(k as f64 * 40.0, f)).await;
    }
    // The first due frame's forward is held at the gate...
    let entered = hold_at_gate(&gate, &mut ws, 360.0, &frames[9]).await;
    assert_eq!(gate.entered.load(Ordering::SeqCst), entered + 1, "the first due frame's forward never started");
    // ...while 20 more frames fall due: none may reach the batcher, each replaces the one waiting.
    for (k, f) in frames.iter().enumerate().skip(10) {
        send(&mut ws, &frame_msg(k as f64 * 40.0, f)).await;
    }
    for _ in 0..500 {
        if sample(&s.metrics().await, "posecast_stream_frames_total", &[]) == 30.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let m = s.metrics().await;
    assert_eq!(sample(&m, "posecast_stream_frames_total", &[]), 30.0);
    assert_eq!(sample(&m, "posecast_queue_depth", &[]), 0.0, "a second forecast of the session was queued");
    assert_eq!(sample(&m, "posecast_stream_forecasts_dropped_total", &[("reason", "in_flight")]), 19.0);
    gate.set(false);
    // The held forecast, then the newest frame's (the first may be superseded in the slot if the
    // writer is slower than a forward); nothing of the 19 in between.
    let last = 29.0 * 40.0;
    let mut received = Vec::new();
    while received.last() != Some(&last) {
        let v = next_json(&mut ws).await;
        assert!(v.get("error").is_none(), "{v}");
        received.push(v["t_ms"].as_f64().unwrap());
    }
    assert!(received == [360.0, last] || received == [last], "{received:?}");
    let m = s.metrics().await;
    let superseded = sample(&m, "posecast_stream_forecasts_dropped_total", &[("reason", "superseded")]);
    assert_eq!(received.len() as f64 + superseded, 2.0);
    assert_eq!(gate.entered.load(Ordering::SeqCst), entered + 2, "21 due frames, two forwards");
    ws.close(None).await.unwrap();
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_watcher_sees_the_sessions_frames_and_forecasts_and_is_closed_when_it_ends() {
    let s = TestServer::cpu(ServerOptions { max_sessions: 4, ..opts() }).await;
    let mut robot = s.connect().await;
    send(&mut robot, &json!({ "name": "robot-1", "coordinates": { "units": "m" } })).await;
    let ready = next_json(&mut robot).await;
    let id = ready["ready"]["session"].as_str().expect("the ready message gives the session's id").to_string();
    assert_eq!(ready["ready"]["name"], "robot-1");
    // A second session may not take the name; the id and the name both find the first.
    let mut other = s.connect().await;
    send(&mut other, &json!({ "name": "robot-1" })).await;
    let refused = next_json(&mut other).await;
    assert_eq!(error_code(&refused), "invalid_config", "{refused}");
    assert!(refused["error"]["message"].as_str().unwrap().contains("in use"), "{refused}");
    let list: Value = s.conn().await.get("/v1/stream/sessions", &[]).await.unwrap().json().unwrap();
    let listed = list["sessions"].as_array().unwrap();
    assert_eq!(listed.len(), 1, "{list}");
    assert_eq!((listed[0]["session"].as_str(), listed[0]["name"].as_str()), (Some(id.as_str()), Some("robot-1")));
    assert_eq!(listed[0]["config"]["coordinates"]["units"], "m");
    let watch_url = |who: &str| format!("ws://{}/v1/stream/watch/{who}", s.addr());
    let (mut by_name, _) = tokio_tungstenite::connect_async(watch_url("robot-1")).await.unwrap();
    let (mut by_id, _) = tokio_tungstenite::connect_async(watch_url(&id)).await.unwrap();
    for w in [&mut by_name, &mut by_id] {
        let hello = next_json(w).await;
        assert_eq!(hello["watching"]["session"].as_str(), Some(id.as_str()), "{hello}");
        assert_eq!(hello["watching"]["config"]["name"], "robot-1");
    }
    // Sessions and watchers share --max-sessions (4): the robot, the session whose config was
    // refused (still open), two watchers: one more watcher is refused.
    match tokio_tungstenite::connect_async(watch_url(&id)).await {
        Err(WsError::Http(resp)) => assert_eq!(resp.status(), 503),
        other => panic!("expected a 503, got {:?}", other.map(|_| ())),
    }
    other.close(None).await.unwrap();
    match tokio_tungstenite::connect_async(watch_url("robot-2")).await {
        Err(WsError::Http(resp)) => assert_eq!(resp.status(), 404),
        other => panic!("expected a 404, got {:?}", other.map(|_| ())),
    }
    // In lockstep: the robot's 10 frames and its forecast; the watchers see the same messages.
    let frames: Vec<Vec<f64>> = walk(17, 10).into_iter().map(|f| f.iter().map(|v| v / 1000.0).collect()).collect();
    for (k, f) in frames.iter().enumerate() {
        send(&mut robot, &frame_msg(k as f64 * 40.0, f)).await;
    }
    let forecast = next_json(&mut robot).await;
    assert_eq!(forecast["t_ms"].as_f64(), Some(360.0), "{forecast}");
    for w in [&mut by_name, &mut by_id] {
        for (k, f) in frames.iter().enumerate() {
            // serde_json's parser is within an ulp, not exact: the echo may differ in the last bit.
            assert_close(&next_json(w).await, &frame_msg(k as f64 * 40.0, f), 1e-12, &format!("frame {k}"));
        }
        assert_eq!(next_json(w).await, forecast);
    }
    let list: Value = s.conn().await.get("/v1/stream/sessions", &[]).await.unwrap().json().unwrap();
    assert_eq!((list["sessions"][0]["frames"].as_u64(), list["sessions"][0]["watchers"].as_u64()), (Some(10), Some(2)), "{list}");
    assert_eq!(list["sessions"][0]["layout"], "h36m-22");
    assert_eq!(sample(&s.metrics().await, "posecast_stream_watchers_open", &[]), 2.0);
    robot.close(None).await.unwrap();
    for w in [&mut by_name, &mut by_id] {
        assert_eq!(next_close(w, Duration::from_secs(5)).await, CloseCode::Normal);
    }
    let list: Value = s.conn().await.get("/v1/stream/sessions", &[]).await.unwrap().json().unwrap();
    assert_eq!(list["sessions"], json!([]));
    s.stop().await;
}

/// A server of the paper's 10 -> 10 model (random weights, served first) and the 10 -> 25 one.
async fn two_models() -> TestServer {
    static SHORT: OnceLock<ModelWeights> = OnceLock::new();
    let short = SHORT.get_or_init(|| ModelWeights::random(&ModelConfig::paper(10, 10), 7));
    let backends = [short, weights()]
        .into_iter()
        .map(|w| ModelBackend { backend: Box::new(CpuBackend::new(w)) as Box<dyn Backend>, fallback: None })
        .collect();
    TestServer::start_models(backends, opts(), true).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_config_picks_the_sessions_model_as_post_predict_would() {
    let s = two_models().await;
    let frames = walk(9, 10);
    // (config, the model that must answer, its forecast frames)
    let cases = [
        (json!({}), "tim-h36m-10-10", 10),
        (json!({ "horizon_ms": 1000 }), "tim-h36m-10-25", 25),
        (json!({ "horizon_ms": 400 }), "tim-h36m-10-10", 10),
        (json!({ "model": "tim-h36m-10-25", "horizon_ms": 400 }), "tim-h36m-10-25", 10),
    ];
    for (config, name, horizon) in cases {
        let mut ws = s.connect().await;
        send(&mut ws, &config).await;
        let ready = next_json(&mut ws).await;
        assert_eq!(ready["ready"]["model"], name, "{config}: {ready}");
        for (k, f) in frames.iter().enumerate() {
            send(&mut ws, &frame_msg(k as f64 * 40.0, f)).await;
        }
        let got = next_json(&mut ws).await;
        assert_eq!(got["forecast"]["model"], name, "{config}");
        assert_eq!(got["forecast"]["frames"].as_array().map(Vec::len), Some(horizon), "{config}");
        let mut body = config.clone();
        body["frames"] = json!(frames);
        body["timestamps_ms"] = json!((0..frames.len()).map(|k| k as f64 * 40.0).collect::<Vec<_>>());
        body["model"] = json!(name);
        assert_close(&got["forecast"], &s.post(&body).await, 1e-5, name);
        ws.close(None).await.unwrap();
    }
    // An unknown name is the config's error, listing the served ones; the session goes on.
    let mut ws = s.connect().await;
    send(&mut ws, &json!({ "model": "tim-h36m-10-50" })).await;
    let e = next_json(&mut ws).await;
    assert_eq!(error_code(&e), "unknown_model");
    assert!(e["error"]["message"].as_str().unwrap().contains("`tim-h36m-10-10`, `tim-h36m-10-25`"), "{e}");
    send(&mut ws, &json!({ "model": "tim-h36m-10-25" })).await;
    assert_eq!(next_json(&mut ws).await["ready"]["model"], "tim-h36m-10-25");
    ws.close(None).await.unwrap();
    s.stop().await;
}
