//! `eapshape probe`: asks a running server's health endpoint, for the
//! container's `HEALTHCHECK` (the slim image has no curl) and for scripts.
//!
//! One HTTP/1.1 `GET` over a plain socket, with a deadline: exit code 0
//! when the answer is `200`, 1 otherwise (refused, timed out, or any other
//! status), 2 for a URL it cannot read.

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use clap::Args;

use super::CliError;
use crate::error::InputError;

/// Where to ask, and how long to wait.
#[derive(Debug, Args)]
pub struct ProbeArgs {
    /// The endpoint: `http://HOST:PORT/PATH` (`/healthz`: the process
    /// answers; `/readyz`: it can also reach its database).
    #[arg(default_value = "http://127.0.0.1:8080/healthz")]
    pub url: String,
    /// Seconds to wait for the whole answer.
    #[arg(long, default_value_t = 2.0)]
    pub timeout_s: f64,
}

pub(super) fn run(args: ProbeArgs) -> Result<(), CliError> {
    let (host, path) = split(&args.url)?;
    let timeout = Duration::from_secs_f64(args.timeout_s.clamp(0.01, 3600.0));
    let failed = |why: String| CliError::Server(format!("{}: {why}", args.url));
    let addr = host
        .to_socket_addrs()
        .map_err(|e| failed(e.to_string()))?
        .next()
        .ok_or_else(|| failed("no address".into()))?;
    let mut stream =
        TcpStream::connect_timeout(&addr, timeout).map_err(|e| failed(e.to_string()))?;
    stream
        .set_read_timeout(Some(timeout))
        .and_then(|()| stream.set_write_timeout(Some(timeout)))
        .map_err(|e| failed(e.to_string()))?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
    )
    .map_err(|e| failed(e.to_string()))?;
    // The status line is all that is needed; a short read is enough.
    let mut head = [0u8; 64];
    let n = stream.read(&mut head).map_err(|e| failed(e.to_string()))?;
    let line = String::from_utf8_lossy(&head[..n]);
    let status = line.split_whitespace().nth(1).unwrap_or("");
    if status == "200" {
        println!("{}: 200", args.url);
        Ok(())
    } else {
        Err(failed(format!(
            "answered {:?}",
            line.lines().next().unwrap_or("")
        )))
    }
}

/// `http://HOST:PORT/PATH` into (`HOST:PORT`, `/PATH`).
fn split(url: &str) -> Result<(&str, &str), CliError> {
    let rest = url.strip_prefix("http://").ok_or_else(|| {
        InputError::invalid(
            "url",
            format!("expected http://HOST:PORT/PATH, got {url:?}"),
        )
    })?;
    let (host, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    if host.is_empty() || !host.contains(':') {
        return Err(InputError::invalid(
            "url",
            format!("expected http://HOST:PORT/PATH with a port, got {url:?}"),
        )
        .into());
    }
    Ok((host, path))
}
