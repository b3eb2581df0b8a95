//! The async runtimes of the commands that talk HTTP, and the signal `serve` stops on.

use anyhow::{Context, Result};
use tokio::runtime::{Builder, Runtime};

/// How many threads a command's runtime gets.
pub enum Threads {
    /// One per core: `serve`.
    PerCore,
    /// This many workers: the load generators, which leave the other cores to the server.
    Workers(u16),
    /// Only the calling thread: `healthcheck`'s one request.
    Caller,
}

pub fn runtime(threads: Threads) -> Result<Runtime> {
    let mut builder = match threads {
        Threads::PerCore => Builder::new_multi_thread(),
        Threads::Workers(n) => {
            let mut b = Builder::new_multi_thread();
            b.worker_threads(usize::from(n));
            b
        }
        Threads::Caller => Builder::new_current_thread(),
    };
    builder.enable_all().build().context("starting the async runtime")
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT: shutting down"),
        _ = term => tracing::info!("SIGTERM: shutting down"),
    }
}
