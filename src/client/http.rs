//! A small HTTP/1.1 client on hyper's connection API: `posecast healthcheck`, `bench-http`,
//! `bench-stream` and the server tests use it. Plain `http://` only.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use axum::body::Bytes;
use axum::http::{HeaderMap, Method, Request, StatusCode};
use http_body_util::{BodyExt, Full};
use hyper::client::conn::http1;
use hyper_util::rt::TokioIo;
use tokio::net::TcpStream;

/// An `http://host:port/path` URL, resolved to one socket address.
#[derive(Clone, Debug, PartialEq)]
pub struct HttpUrl {
    pub addr: SocketAddr,
    /// The `Host` header: the host as written, and the port.
    pub authority: String,
    /// Path and query, at least `/`.
    pub path: String,
}

impl HttpUrl {
    /// Parse a URL whose host is an IP address or `localhost` (taken as 127.0.0.1; no DNS).
    pub fn parse(url: &str) -> Result<Self> {
        let rest = url.strip_prefix("http://").with_context(|| format!("{url}: only http:// URLs are supported"))?;
        let (authority, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, "/"),
        };
        if authority.is_empty() || authority.contains('@') {
            bail!("{url}: expected http://HOST:PORT/PATH");
        }
        let (host, port) = if let Some(v6) = authority.strip_prefix('[') {
            let (h, p) = v6.split_once(']').with_context(|| format!("{url}: unclosed [ in the host"))?;
            (h, p.strip_prefix(':'))
        } else {
            match authority.rsplit_once(':') {
                Some((h, p)) => (h, Some(p)),
                None => (authority, None),
            }
        };
        let port: u16 = match port {
            Some(p) => p.parse().with_context(|| format!("{url}: bad port {p:?}"))?,
            None => 80,
        };
        let ip: IpAddr = if host.eq_ignore_ascii_case("localhost") {
            IpAddr::V4(Ipv4Addr::LOCALHOST)
        } else {
            host.parse().with_context(|| format!("{url}: the host must be an IP address or localhost, got {host:?}"))?
        };
        Ok(HttpUrl { addr: SocketAddr::new(ip, port), authority: authority.to_string(), path: path.to_string() })
    }

    /// This URL with another path.
    pub fn with_path(&self, path: &str) -> Self {
        HttpUrl { path: path.to_string(), ..self.clone() }
    }
}

/// A response, body read in full.
#[derive(Debug)]
pub struct HttpResponse {
    pub status: StatusCode,
    pub headers: HeaderMap,
    pub body: Bytes,
}

impl HttpResponse {
    pub fn json(&self) -> Result<serde_json::Value> {
        serde_json::from_slice(&self.body).with_context(|| format!("response is not JSON: {}", self.text()))
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }
}

/// One keep-alive connection; requests on it go one after another.
pub struct Connection {
    sender: http1::SendRequest<Full<Bytes>>,
    authority: String,
}

impl Connection {
    pub async fn open(url: &HttpUrl) -> Result<Self> {
        let stream = TcpStream::connect(url.addr).await.with_context(|| format!("connecting to {}", url.addr))?;
        stream.set_nodelay(true)?;
        let (sender, conn) = http1::handshake(TokioIo::new(stream)).await.context("HTTP handshake")?;
        // Drives the connection; ends when `sender` is dropped or the server closes it.
        tokio::spawn(async move {
            let _ = conn.await;
        });
        Ok(Connection { sender, authority: url.authority.clone() })
    }

    /// Send one request. `headers` are added as given (e.g. `content-type`).
    pub async fn send(&mut self, method: Method, path: &str, headers: &[(&str, &str)], body: Bytes) -> Result<HttpResponse> {
        self.sender.ready().await.context("connection closed")?;
        let mut req = Request::builder().method(method).uri(path).header("host", &self.authority);
        for (k, v) in headers {
            req = req.header(*k, *v);
        }
        let req = req.body(Full::new(body)).context("building the request")?;
        let resp = self.sender.send_request(req).await.context("sending the request")?;
        let (parts, body) = resp.into_parts();
        let body = body.collect().await.context("reading the response body")?.to_bytes();
        Ok(HttpResponse { status: parts.status, headers: parts.headers, body })
    }

    pub async fn get(&mut self, path: &str, headers: &[(&str, &str)]) -> Result<HttpResponse> {
        self.send(Method::GET, path, headers, Bytes::new()).await
    }

    pub async fn post_json(&mut self, path: &str, headers: &[(&str, &str)], body: impl Into<Bytes>) -> Result<HttpResponse> {
        let mut h = vec![("content-type", "application/json")];
        h.extend_from_slice(headers);
        self.send(Method::POST, path, &h, body.into()).await
    }
}

/// One request on a fresh connection, within `timeout`.
pub async fn request(url: &HttpUrl, method: Method, headers: &[(&str, &str)], body: Bytes, timeout: Duration) -> Result<HttpResponse> {
    let work = async {
        let mut c = Connection::open(url).await?;
        c.send(method, &url.path, headers, body).await
    };
    tokio::time::timeout(timeout, work).await.with_context(|| format!("no answer from {} within {timeout:?}", url.addr))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_urls() {
        let u = HttpUrl::parse("http://127.0.0.1:8080/healthz").unwrap();
        assert_eq!(u.addr, "127.0.0.1:8080".parse().unwrap());
        assert_eq!(u.path, "/healthz");
        let u = HttpUrl::parse("http://localhost:9").unwrap();
        assert_eq!((u.addr.port(), u.path.as_str(), u.addr.ip().is_loopback()), (9, "/", true));
        let u = HttpUrl::parse("http://[::1]:81/x?y=1").unwrap();
        assert_eq!((u.addr.port(), u.path.as_str()), (81, "/x?y=1"));
        assert!(HttpUrl::parse("https://127.0.0.1/").is_err());
        assert!(HttpUrl::parse("http://example.com/").is_err());
        assert!(HttpUrl::parse("http://127.0.0.1:99999/").is_err());
    }
}
