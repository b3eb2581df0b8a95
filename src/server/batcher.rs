//! Dynamic batching: concurrent requests, and the sequences within them, share one forward.
//!
//! One dedicated thread owns the backend and runs every forward, so the async runtime's
//! workers never block on the model. Handlers [`Batcher::submit`] a job (a request's
//! sequences) and await a oneshot with exactly that job's outputs.
//!
//! The thread gathers jobs until one of these holds, then runs the forward:
//! - the batch holds `max_batch` sequences;
//! - `max_delay` has passed since the oldest waiting job was queued;
//! - no other request is on its way (none whose body has arrived is being parsed by a
//!   handler), so waiting could not grow the batch: a lone client pays no batching delay.
//!   A body still arriving does not count: a stalled upload would make every batch wait
//!   its full `max_delay`.
//!
//! While a forward runs, new jobs queue up and go together in the next one, so batches grow
//! with the load on their own. A job larger than the room left is split: its first sequences
//! ride in this forward, the rest in the next, and its caller is answered once all are done.
//!
//! The queue is bounded in sequences (`queue_capacity`), counted from `submit` until the
//! sequences enter a forward; `submit` refuses at once when a job does not fit.
//!
//! A forward that fails or panics answers its callers with an error and the thread goes on.
//! A device failure (`Device`/`DeviceLost`) also marks the server not ready; when a fallback
//! backend was given (the CPU, for a GPU server), the thread switches to it, retries the
//! batch once, and is ready again.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::backend::{Backend, BackendError};
use crate::server::metrics::ModelMetrics;

/// Builds the backend to switch to after a device failure.
pub type Fallback = Box<dyn FnOnce() -> Result<Box<dyn Backend>, String> + Send>;

#[derive(Clone, Debug)]
pub struct BatcherOptions {
    pub max_batch: usize,
    pub max_delay: Duration,
    /// Sequences that may wait for a forward at once.
    pub queue_capacity: usize,
}

/// Why a forward produced no output for a job.
#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum ForwardError {
    #[error("device failure: {0}")]
    Device(String),
    #[error("out of device memory: {0}")]
    OutOfMemory(String),
    #[error("the forward panicked: {0}")]
    Panicked(String),
    #[error("{0}")]
    Internal(String),
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SubmitError {
    #[error("the queue is full")]
    QueueFull,
    #[error("the batcher is closed")]
    Closed,
}

pub type Reply = oneshot::Receiver<Result<Vec<f32>, ForwardError>>;

struct Job {
    input: Vec<f32>,
    n: usize,
    reply: oneshot::Sender<Result<Vec<f32>, ForwardError>>,
    queued_at: Instant,
    /// Whether its sequences count against the queue capacity (warm-up does not).
    counted: bool,
}

/// What the handlers and the batcher thread share.
struct Shared {
    /// Sequences submitted and not yet in a forward.
    queued: AtomicUsize,
    /// Requests a handler is parsing (body received): jobs that are about to come.
    incoming: AtomicUsize,
    ready: AtomicBool,
    /// (backend kind, adapter/device name) in use.
    backend: RwLock<(String, String)>,
    metrics: Arc<ModelMetrics>,
}

impl Shared {
    fn set_ready(&self, ready: bool) {
        self.ready.store(ready, Ordering::SeqCst);
        self.metrics.set_ready(ready);
    }

    fn dequeue(&self, sequences: usize) {
        let left = self.queued.fetch_sub(sequences, Ordering::SeqCst).saturating_sub(sequences);
        self.metrics.queue_depth.set(left as f64);
    }
}

pub struct Batcher {
    tx: Mutex<Option<mpsc::Sender<Job>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
    shared: Arc<Shared>,
    opts: BatcherOptions,
    /// Values in one sequence's input and output.
    per_in: usize,
    per_out: usize,
}

/// Counts a request as incoming while it lives (see [`Batcher::incoming`]).
pub struct IncomingGuard {
    shared: Arc<Shared>,
}

impl Drop for IncomingGuard {
    fn drop(&mut self) {
        self.shared.incoming.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Batcher {
    /// Start the batcher thread. The server is not ready until [`Batcher::warm_up`] succeeds.
    pub fn start(
        backend: Box<dyn Backend>,
        fallback: Option<Fallback>,
        opts: BatcherOptions,
        metrics: Arc<ModelMetrics>,
    ) -> std::io::Result<Self> {
        let config = backend.config().clone();
        let (kind, device) = (backend.kind().to_string(), backend.device_name());
        metrics.set_backend(&kind, &device, None);
        let shared = Arc::new(Shared {
            queued: AtomicUsize::new(0),
            incoming: AtomicUsize::new(0),
            ready: AtomicBool::new(false),
            backend: RwLock::new((kind, device)),
            metrics,
        });
        let (tx, rx) = mpsc::channel();
        let worker = Worker {
            backend,
            fallback,
            shared: shared.clone(),
            opts: opts.clone(),
            pending: VecDeque::new(),
            pending_seqs: 0,
            per_in: config.nodes * config.input_n,
            per_out: config.nodes * config.seq_len(),
        };
        let thread = std::thread::Builder::new().name("posecast-batcher".into()).spawn(move || worker.run(rx))?;
        Ok(Batcher {
            tx: Mutex::new(Some(tx)),
            thread: Mutex::new(Some(thread)),
            shared,
            opts,
            per_in: config.nodes * config.input_n,
            per_out: config.nodes * config.seq_len(),
        })
    }

    pub fn options(&self) -> &BatcherOptions {
        &self.opts
    }

    pub fn is_ready(&self) -> bool {
        self.shared.ready.load(Ordering::SeqCst)
    }

    /// Sequences waiting for a forward.
    pub fn queue_depth(&self) -> usize {
        self.shared.queued.load(Ordering::SeqCst)
    }

    /// The backend kind and adapter in use (they change after a fallback).
    pub fn backend(&self) -> (String, String) {
        match self.shared.backend.read() {
            Ok(b) => b.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    /// Mark a request as on its way to [`Batcher::submit`] while the guard lives, so the
    /// batcher waits for it (up to `max_delay`) rather than run a smaller batch.
    pub fn incoming(&self) -> IncomingGuard {
        self.shared.incoming.fetch_add(1, Ordering::SeqCst);
        IncomingGuard { shared: self.shared.clone() }
    }

    /// Queue `n` sequences, `input` (n, nodes, input_n), for a forward. The reply carries the
    /// outputs (n, nodes, input_n + output_n).
    pub fn submit(&self, input: Vec<f32>, n: usize) -> Result<Reply, SubmitError> {
        self.enqueue(input, n, true)
    }

    fn enqueue(&self, input: Vec<f32>, n: usize, counted: bool) -> Result<Reply, SubmitError> {
        if n == 0 && input.is_empty() {
            // Nothing to forecast; a job without sequences would never be forwarded.
            let (tx, rx) = oneshot::channel();
            let _ = tx.send(Ok(Vec::new()));
            return Ok(rx);
        }
        if input.len() != n * self.per_in {
            // The handlers only submit validated requests; refuse rather than corrupt a batch.
            let (tx, rx) = oneshot::channel();
            let _ = tx.send(Err(ForwardError::Internal(format!("job holds {} values for {n} sequences of {}", input.len(), self.per_in))));
            return Ok(rx);
        }
        if counted {
            let cap = self.opts.queue_capacity;
            let reserved = self.shared.queued.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |q| (q + n <= cap).then_some(q + n));
            match reserved {
                Ok(before) => self.shared.metrics.queue_depth.set((before + n) as f64),
                Err(_) => {
                    self.shared.metrics.queue_rejections.increment(1);
                    return Err(SubmitError::QueueFull);
                }
            }
        }
        let (reply, rx) = oneshot::channel();
        let job = Job { input, n, reply, queued_at: Instant::now(), counted };
        let sent = match self.tx.lock() {
            Ok(tx) => tx.as_ref().map(|tx| tx.send(job).is_ok()).unwrap_or(false),
            Err(_) => false,
        };
        if !sent {
            if counted {
                self.shared.dequeue(n);
            }
            return Err(SubmitError::Closed);
        }
        Ok(rx)
    }

    /// Run one forward on zeros, bypassing the queue limit; the server is ready once it
    /// succeeds.
    pub async fn warm_up(&self) -> Result<(), ForwardError> {
        let rx = self.enqueue(vec![0.0; self.per_in], 1, false).map_err(|e| ForwardError::Internal(format!("warm-up: {e}")))?;
        let out = rx.await.map_err(|_| ForwardError::Internal("warm-up: the batcher stopped".into()))??;
        if out.len() != self.per_out || out.iter().any(|v| !v.is_finite()) {
            return Err(ForwardError::Internal("warm-up forward returned a wrong or non-finite output".into()));
        }
        self.shared.set_ready(true);
        Ok(())
    }

    /// Stop taking jobs, let the thread finish every queued one, and wait for it to exit.
    /// Blocks: call it from a blocking context.
    pub fn close(&self) {
        if let Ok(mut tx) = self.tx.lock() {
            tx.take();
        }
        let thread = self.thread.lock().ok().and_then(|mut t| t.take());
        if let Some(t) = thread {
            if t.join().is_err() {
                tracing::error!("the batcher thread panicked");
            }
        }
    }
}

/// A job being served, possibly over several forwards.
struct Pending {
    job: Job,
    /// Sequences forwarded so far.
    done: usize,
    out: Vec<f32>,
}

struct Worker {
    backend: Box<dyn Backend>,
    fallback: Option<Fallback>,
    shared: Arc<Shared>,
    opts: BatcherOptions,
    pending: VecDeque<Pending>,
    /// Sequences in `pending` not yet forwarded.
    pending_seqs: usize,
    per_in: usize,
    per_out: usize,
}

/// How often a waiting batcher looks again at whether more requests are on their way.
const POLL: Duration = Duration::from_micros(200);

impl Worker {
    fn run(mut self, rx: mpsc::Receiver<Job>) {
        let mut open = true;
        while open || !self.pending.is_empty() {
            if self.pending.is_empty() {
                match rx.recv() {
                    Ok(job) => self.push(job),
                    Err(_) => break,
                }
            }
            open = self.gather(&rx);
            self.drop_cancelled();
            if self.pending_seqs > 0 {
                self.forward_batch();
            }
        }
        tracing::debug!("batcher stopped");
    }

    fn push(&mut self, job: Job) {
        self.pending_seqs += job.n;
        let capacity = job.n * self.per_out;
        self.pending.push_back(Pending { job, done: 0, out: Vec::with_capacity(capacity) });
    }

    /// Take jobs until the batch is full, the oldest has waited `max_delay`, or no more are
    /// coming. Returns whether the channel is still open.
    fn gather(&mut self, rx: &mpsc::Receiver<Job>) -> bool {
        loop {
            while self.pending_seqs < self.opts.max_batch {
                match rx.try_recv() {
                    Ok(job) => self.push(job),
                    Err(mpsc::TryRecvError::Empty) => break,
                    Err(mpsc::TryRecvError::Disconnected) => return false,
                }
            }
            if self.pending_seqs >= self.opts.max_batch || self.shared.incoming.load(Ordering::SeqCst) == 0 {
                return true;
            }
            let Some(oldest) = self.pending.front() else { return true };
            let deadline = oldest.job.queued_at + self.opts.max_delay;
            let now = Instant::now();
            if now >= deadline {
                return true;
            }
            match rx.recv_timeout((deadline - now).min(POLL)) {
                Ok(job) => self.push(job),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => return false,
            }
        }
    }

    /// Forget jobs whose caller went away (client disconnected) before they were started.
    fn drop_cancelled(&mut self) {
        let mut kept = VecDeque::with_capacity(self.pending.len());
        for p in self.pending.drain(..) {
            if p.done == 0 && p.job.reply.is_closed() {
                self.pending_seqs -= p.job.n;
                if p.job.counted {
                    self.shared.dequeue(p.job.n);
                }
            } else {
                kept.push_back(p);
            }
        }
        self.pending = kept;
    }

    fn forward_batch(&mut self) {
        // The batch: a prefix of the pending jobs, the last one possibly in part.
        let mut room = self.opts.max_batch;
        let mut parts: Vec<usize> = Vec::new();
        let mut input = Vec::with_capacity(self.pending_seqs.min(room) * self.per_in);
        let mut counted = 0;
        for p in &self.pending {
            if room == 0 {
                break;
            }
            let take = (p.job.n - p.done).min(room);
            input.extend_from_slice(&p.job.input[p.done * self.per_in..(p.done + take) * self.per_in]);
            parts.push(take);
            if p.job.counted {
                counted += take;
            }
            room -= take;
        }
        let batch: usize = parts.iter().sum();
        self.pending_seqs -= batch;
        self.shared.dequeue(counted);

        let started = Instant::now();
        for p in self.pending.iter().take(parts.len()).filter(|p| p.done == 0 && p.job.counted) {
            self.shared.metrics.queue_wait.record(started.duration_since(p.job.queued_at).as_secs_f64());
        }
        let result = self.forward(&input, batch);
        let m = &self.shared.metrics;
        m.forward_seconds.record(started.elapsed().as_secs_f64());
        m.batch_size.record(batch as f64);

        match result {
            Ok(out) => {
                m.forecasts.increment(batch as u64);
                let mut offset = 0;
                for (p, take) in self.pending.iter_mut().zip(&parts) {
                    let len = take * self.per_out;
                    p.out.extend_from_slice(&out[offset..offset + len]);
                    p.done += take;
                    offset += len;
                }
                while self.pending.front().is_some_and(|p| p.done == p.job.n) {
                    if let Some(p) = self.pending.pop_front() {
                        // The caller may have gone away; nothing to do then.
                        let _ = p.job.reply.send(Ok(p.out));
                    }
                }
            }
            Err(e) => {
                // Every job in this batch fails, including the rest of a split one.
                for take in parts {
                    if let Some(p) = self.pending.pop_front() {
                        let left = p.job.n - p.done - take;
                        self.pending_seqs -= left;
                        if p.job.counted {
                            self.shared.dequeue(left);
                        }
                        let _ = p.job.reply.send(Err(e.clone()));
                    }
                }
            }
        }
    }

    /// One forward with every failure caught, and the device-failure recovery.
    fn forward(&mut self, input: &[f32], batch: usize) -> Result<Vec<f32>, ForwardError> {
        match self.try_forward(input, batch) {
            Err(ForwardError::Device(msg)) => {
                tracing::error!(error = %msg, batch, "device failure: marking the server not ready");
                self.shared.set_ready(false);
                if !self.switch_to_fallback() {
                    return Err(ForwardError::Device(msg));
                }
                let retried = self.try_forward(input, batch);
                if retried.is_ok() {
                    self.shared.set_ready(true);
                    tracing::warn!("serving on the fallback backend: ready again");
                }
                retried
            }
            other => other,
        }
    }

    fn switch_to_fallback(&mut self) -> bool {
        let Some(make) = self.fallback.take() else { return false };
        match catch_unwind(AssertUnwindSafe(make)) {
            Ok(Ok(backend)) => {
                let (kind, device) = (backend.kind().to_string(), backend.device_name());
                tracing::warn!(backend = %kind, adapter = %device, "falling back to another backend after a device failure");
                let m = &self.shared.metrics;
                m.fallbacks.increment(1);
                match self.shared.backend.write() {
                    Ok(mut b) => {
                        m.set_backend(&kind, &device, Some((&b.0, &b.1)));
                        *b = (kind, device);
                    }
                    Err(_) => m.set_backend(&kind, &device, None),
                }
                self.backend = backend;
                true
            }
            Ok(Err(e)) => {
                tracing::error!(error = %e, "cannot open the fallback backend");
                false
            }
            Err(_) => {
                tracing::error!("opening the fallback backend panicked");
                false
            }
        }
    }

    fn try_forward(&self, input: &[f32], batch: usize) -> Result<Vec<f32>, ForwardError> {
        let m = &self.shared.metrics;
        let fail = |reason: &'static str, e: ForwardError| {
            m.forward_error(reason);
            Err(e)
        };
        match catch_unwind(AssertUnwindSafe(|| self.backend.forward(input, batch))) {
            Ok(Ok(out)) if out.len() == batch * self.per_out => Ok(out),
            Ok(Ok(out)) => fail(
                "bad_output",
                ForwardError::Internal(format!("the backend returned {} values for {batch} sequences of {}", out.len(), self.per_out)),
            ),
            Ok(Err(BackendError::Device(msg) | BackendError::DeviceLost(msg))) => fail("device", ForwardError::Device(msg)),
            Ok(Err(BackendError::OutOfMemory(msg))) => {
                tracing::error!(error = %msg, batch, "out of device memory");
                fail("out_of_memory", ForwardError::OutOfMemory(msg))
            }
            Ok(Err(e)) => {
                tracing::error!(error = %e, batch, "forward failed");
                fail("backend_error", ForwardError::Internal(e.to_string()))
            }
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                tracing::error!(error = %msg, batch, "the forward panicked; its requests fail, the server goes on");
                fail("panic", ForwardError::Panicked(msg))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::weights::ModelWeights;

    fn batcher(max_batch: usize, queue: usize) -> (Batcher, ModelConfig) {
        let c = ModelConfig::paper(10, 25);
        let w = ModelWeights::random(&c, 3);
        let metrics = Arc::new(ModelMetrics::new(&Arc::new(crate::server::metrics::Metrics::new()), &c, queue));
        let opts = BatcherOptions { max_batch, max_delay: Duration::from_millis(1), queue_capacity: queue };
        let b = Batcher::start(Box::new(crate::cpu::CpuBackend::new(&w)), None, opts, metrics).expect("thread");
        (b, c)
    }

    #[test]
    fn split_job_gets_all_its_outputs_in_order() {
        let (b, c) = batcher(2, 16);
        let per_in = c.nodes * c.input_n;
        let input: Vec<f32> = (0..5 * per_in).map(|i| (i % 97) as f32).collect();
        let rx = b.submit(input.clone(), 5).expect("queued");
        let out = rx.blocking_recv().expect("answered").expect("forward");
        let w = ModelWeights::random(&c, 3);
        let want = crate::cpu::CpuBackend::new(&w).forward(&input, 5).expect("forward");
        assert_eq!(out.len(), want.len());
        let diff = out.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(diff < 1e-3, "{diff}");
        assert_eq!(b.queue_depth(), 0);
        b.close();
    }

    #[test]
    fn refuses_what_does_not_fit_and_closes() {
        let (b, c) = batcher(4, 3);
        let per_in = c.nodes * c.input_n;
        assert_eq!(b.submit(vec![0.0; 4 * per_in], 4).err(), Some(SubmitError::QueueFull));
        let empty = b.submit(Vec::new(), 0).expect("answered at once").blocking_recv().expect("reply");
        assert_eq!(empty, Ok(Vec::new()));
        let wrong = b.submit(vec![0.0; 3], 1).expect("answered at once").blocking_recv().expect("reply");
        assert!(matches!(wrong, Err(ForwardError::Internal(_))));
        b.close();
        assert_eq!(b.submit(vec![0.0; per_in], 1).err(), Some(SubmitError::Closed));
    }
}
