//! `maniflow serve` as a process: the connection cap at the open-file limit and a clean stop on
//! SIGTERM.

use std::process::Command;

mod common;
use common::{convert_fixture, fails, fixture, s};

/// Issue 10: the connection cap follows the open-file limit. Under `ulimit -n 48` the server
/// holds at most 48 - 16 = 32 connections whatever `--max-connections` says: the 33rd upgrade
/// gets HTTP 503, `/healthz` still answers at the cap, and a slot frees when a client leaves.
#[test]
fn serve_caps_connections_at_the_open_file_limit() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ref");
    convert_fixture(&fixture("xyz"), &ckpt);
    let mut cmd = Command::new("sh");
    cmd.args([
        "-c",
        "ulimit -n 48 && exec \"$0\" serve --checkpoint \"$1\" --port 0 --max-connections 1000",
        env!("CARGO_BIN_EXE_maniflow"),
        s(&ckpt),
    ]);
    let (mut child, port, _out) = start_server(cmd);
    // A WebSocket upgrade by hand; returns the socket and the status line of the answer.
    let upgrade = || {
        let mut c = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        c.set_read_timeout(Some(std::time::Duration::from_secs(10)))
            .unwrap();
        c.write_all(
            b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
              Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        )
        .unwrap();
        let mut head = Vec::new();
        let mut byte = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") && c.read(&mut byte).is_ok_and(|n| n == 1) {
            head.push(byte[0]);
        }
        let status = String::from_utf8_lossy(&head)
            .lines()
            .next()
            .unwrap_or("")
            .to_string();
        (c, status)
    };
    let mut open = Vec::new();
    for i in 0..32 {
        let (c, status) = upgrade();
        assert!(status.contains(" 101 "), "connection {i}: {status:?}");
        open.push(c);
    }
    let (_, status) = upgrade();
    assert!(status.contains(" 503 "), "past the cap: {status:?}");
    // Issue 32: silent sockets at the cap under this descriptor limit made `/healthz` time out
    // (each held the accept thread, then the descriptors ran out). Now the health probe is
    // answered at once and every silent socket gets its 503.
    let silent: Vec<_> = (0..80)
        .map(|_| std::net::TcpStream::connect(("127.0.0.1", port)).unwrap())
        .collect();
    let started = std::time::Instant::now();
    let mut health = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    health
        .set_read_timeout(Some(std::time::Duration::from_secs(5)))
        .unwrap();
    health
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut answer = String::new();
    health.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    let took = started.elapsed();
    assert!(
        took < std::time::Duration::from_secs(2),
        "/healthz took {took:?}"
    );
    for mut c in silent {
        c.set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut answer = String::new();
        let _ = c.read_to_string(&mut answer);
        assert!(
            answer.is_empty() || answer.starts_with("HTTP/1.1 503"),
            "{answer}"
        );
    }
    let mut health = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    health
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut answer = String::new();
    health.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    drop(open.pop());
    let started = std::time::Instant::now();
    loop {
        let (c, status) = upgrade();
        if status.contains(" 101 ") {
            drop(c);
            break;
        }
        assert!(
            started.elapsed() < std::time::Duration::from_secs(5),
            "no slot freed: {status:?}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    drop(open);
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(child.0.id() as i32, libc::SIGTERM) };
    let status = child.0.wait().unwrap();
    assert!(status.success(), "serve exited with {status:?}");
}

/// A child process killed when the test ends, passed or failed (a failing assertion must not
/// leave a server running).
struct KillOnDrop(std::process::Child);

/// Starts `cmd` (a `maniflow serve` on port 0) and reads the port from its first line; also
/// the rest of its standard output.
fn start_server(
    mut cmd: Command,
) -> (
    KillOnDrop,
    u16,
    std::io::BufReader<std::process::ChildStdout>,
) {
    use std::io::BufRead;
    let mut child = cmd.stdout(std::process::Stdio::piped()).spawn().unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let child = KillOnDrop(child);
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let port: u16 = line
        .split("ws://127.0.0.1:")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {line:?}"));
    (child, port, out)
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Issue 10: `maniflow serve` stops on SIGTERM (exit 0, a summary line) instead of dying
/// mid-request; bad server limits are refused before anything starts.
#[test]
fn serve_stops_cleanly_on_sigterm() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let fx = fixture("xyz");
    let ckpt = dir.path().join("ref");
    convert_fixture(&fx, &ckpt);
    let e = fails(&["serve", "--checkpoint", s(&ckpt), "--max-batch", "0"]);
    assert!(e.contains("--max-batch"), "{e}");
    let e = fails(&["serve", "--checkpoint", s(&ckpt), "--idle-timeout-s", "nan"]);
    assert!(e.contains("--idle-timeout-s"), "{e}");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_maniflow"));
    cmd.args(["serve", "--checkpoint", s(&ckpt), "--port", "0"]);
    let (mut child, port, mut out) = start_server(cmd);
    let mut health = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    health
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut answer = String::new();
    health.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(child.0.id() as i32, libc::SIGTERM) };
    let status = child.0.wait().unwrap();
    let mut rest = String::new();
    out.read_to_string(&mut rest).unwrap();
    assert!(status.success(), "serve exited with {status:?}: {rest}");
    assert!(rest.contains("stopped: 0 requests served"), "{rest}");
}
