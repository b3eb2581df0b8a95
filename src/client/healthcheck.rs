//! `posecast healthcheck`: one `GET` on a fresh connection, success on 200. It is the
//! container's HEALTHCHECK, so with no URL it probes the `/healthz` of the server that
//! `posecast serve` starts with the same `POSECAST_ADDR`.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use axum::body::Bytes;
use axum::http::{Method, StatusCode};

use super::http::{request, HttpUrl};

/// The `/healthz` URL of the server that `serve` would start with this `POSECAST_ADDR`
/// (8080 when unset), on loopback.
pub fn default_url(posecast_addr: Option<&str>) -> Result<String> {
    let port = match posecast_addr {
        None => 8080,
        Some(a) => a.parse::<SocketAddr>().with_context(|| format!("POSECAST_ADDR {a:?} is not an address like 0.0.0.0:8080"))?.port(),
    };
    Ok(format!("http://127.0.0.1:{port}/healthz"))
}

/// How long a probe may take: `seconds` held to 0.1 ... 60 s.
pub fn timeout(seconds: f64) -> Result<Duration> {
    if seconds.is_nan() {
        bail!("--timeout-s must be a number of seconds");
    }
    Ok(Duration::from_secs_f64(seconds.clamp(0.1, 60.0)))
}

/// `GET url` within `timeout`: an error unless the answer is 200.
pub async fn probe(url_text: &str, timeout: Duration) -> Result<()> {
    let url = HttpUrl::parse(url_text)?;
    let r = request(&url, Method::GET, &[], Bytes::new(), timeout).await?;
    if r.status != StatusCode::OK {
        bail!("{url_text} answered {}: {}", r.status, r.text());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_url_follows_posecast_addr() {
        assert_eq!(default_url(None).unwrap(), "http://127.0.0.1:8080/healthz");
        assert_eq!(default_url(Some("0.0.0.0:9191")).unwrap(), "http://127.0.0.1:9191/healthz");
        assert_eq!(default_url(Some("[::]:81")).unwrap(), "http://127.0.0.1:81/healthz");
        let e = default_url(Some("localhost")).unwrap_err().to_string();
        assert!(e.contains("POSECAST_ADDR \"localhost\" is not an address"), "{e}");
    }

    #[test]
    fn the_timeout_is_held_to_a_tenth_of_a_second_to_a_minute() {
        assert_eq!(timeout(3.0).unwrap(), Duration::from_secs(3));
        assert_eq!(timeout(0.0).unwrap(), Duration::from_millis(100));
        assert_eq!(timeout(f64::INFINITY).unwrap(), Duration::from_secs(60));
        assert!(timeout(f64::NAN).is_err());
    }
}
