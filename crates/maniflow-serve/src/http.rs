//! The plain-HTTP side of the server's port: `GET /healthz` and `GET /metrics` answer without a
//! WebSocket upgrade, and refusals (the connection table is full) are HTTP 503 answers. Only the
//! request head is looked at; nothing here waits on a client.

use std::io::Write;
use std::net::TcpStream;

/// Bytes of a request head looked at (a request line and a few headers).
pub(crate) const HEAD_BYTES: usize = 1024;

/// What a request head asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Request {
    /// `GET /healthz`.
    Health,
    /// `GET /metrics`.
    Metrics,
    /// A WebSocket upgrade (the openpi protocol).
    Upgrade,
    /// Anything else, or a head that is not there yet.
    Other,
}

/// Whether `head` holds the whole request head (up to the blank line) or as much as is read.
pub(crate) fn head_complete(head: &[u8]) -> bool {
    head.len() >= HEAD_BYTES || head.windows(4).any(|w| w == b"\r\n\r\n")
}

/// What the request head `head` asks for.
pub(crate) fn classify(head: &[u8]) -> Request {
    let head = String::from_utf8_lossy(head).to_ascii_lowercase();
    if head.contains("upgrade: websocket") {
        Request::Upgrade
    } else if head.starts_with("get /healthz") {
        Request::Health
    } else if head.starts_with("get /metrics") {
        Request::Metrics
    } else {
        Request::Other
    }
}

/// Writes an HTTP/1.1 answer with `status` (e.g. `200 OK`) and a plain-text `body`, then the
/// connection is to be closed (errors ignored: the client may be gone). `extra` headers end in
/// `\r\n` each.
pub(crate) fn respond(stream: &TcpStream, status: &str, extra: &str, body: &str) {
    let mut s = stream;
    let _ = s.write_all(
        format!(
            "HTTP/1.1 {status}\r\ncontent-type: text/plain; version=0.0.4\r\n\
             content-length: {}\r\n{extra}connection: close\r\n\r\n{body}",
            body.len()
        )
        .as_bytes(),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heads_are_classified_by_their_request_line_and_upgrade_header() {
        assert_eq!(classify(b"GET /healthz HTTP/1.1\r\n\r\n"), Request::Health);
        assert_eq!(classify(b"get /metrics HTTP/1.1\r\n"), Request::Metrics);
        assert_eq!(
            classify(b"GET / HTTP/1.1\r\nUpgrade: websocket\r\n\r\n"),
            Request::Upgrade
        );
        assert_eq!(classify(b"POST /healthz HTTP/1.1\r\n\r\n"), Request::Other);
        assert_eq!(classify(b""), Request::Other);
        assert!(head_complete(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"));
        assert!(!head_complete(b"GET / HTTP/1.1\r\nHost: x\r\n"));
        assert!(head_complete(&[b'a'; HEAD_BYTES]));
    }
}
