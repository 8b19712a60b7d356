//! Issue 32: the limits that keep one client or a crowd of silent sockets from taking the server
//! down: the accept loop never waits on a client at the cap, one peer address holds at most its
//! share of the slots, a socket that never asks is closed long before one that has asked, and a
//! stop under load ends every connection with a close frame within a second or two.

use std::io::{Read, Write};
use std::net::{Ipv4Addr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use maniflow_serve::{Execution, ServerConfig};
use tungstenite::Message;

mod common;
use common::*;

/// `GET /healthz`, and how long the answer took.
fn timed_health(port: u16) -> (String, Duration) {
    let started = Instant::now();
    let answer = http_get(port, "/healthz");
    (answer, started.elapsed())
}

/// A TCP connection to the server on `port` from the loopback address `from` (any 127.x.y.z
/// is a local address on Linux): a second client machine, as the server sees it.
fn connect_from(from: Ipv4Addr, port: u16) -> TcpStream {
    use std::os::fd::FromRawFd;
    let sockaddr = |ip: Ipv4Addr, port: u16| libc::sockaddr_in {
        sin_family: libc::AF_INET as libc::sa_family_t,
        sin_port: port.to_be(),
        sin_addr: libc::in_addr {
            s_addr: u32::from(ip).to_be(),
        },
        sin_zero: [0; 8],
    };
    let len = std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
    // SAFETY: a fresh socket, bound and connected with valid sockaddr_in structs of the size
    // given; the descriptor is handed to TcpStream, which owns and closes it.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM, 0);
        assert!(fd >= 0, "socket");
        let local = sockaddr(from, 0);
        let remote = sockaddr(Ipv4Addr::LOCALHOST, port);
        assert_eq!(
            libc::bind(fd, &local as *const _ as *const libc::sockaddr, len),
            0
        );
        assert_eq!(
            libc::connect(fd, &remote as *const _ as *const libc::sockaddr, len),
            0
        );
        TcpStream::from_raw_fd(fd)
    }
}

/// A WebSocket upgrade on `stream`: the status line of the answer.
fn upgrade_status(mut stream: TcpStream) -> (TcpStream, String) {
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .unwrap();
    stream
        .write_all(
            b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
              Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        )
        .unwrap();
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") && stream.read(&mut byte).is_ok_and(|n| n == 1) {
        head.push(byte[0]);
    }
    let text = String::from_utf8_lossy(&head).to_string();
    (stream, text)
}

/// At the cap, 150 silent sockets arrive at once: before the fix each held the single accept
/// thread for 200 ms in turn (30 s in all), so `/healthz` timed out and new clients waited.
/// Now probes are answered at once, the silent sockets get 503, and a freed slot is taken by
/// the next client right away.
#[test]
fn silent_sockets_at_the_cap_do_not_hold_the_accept_loop() {
    let cfg = ServerConfig {
        n_points: 20,
        max_connections: 2,
        ..ServerConfig::new(1, Execution::Chunk)
    };
    let (port, stop, server, thread) = serve_with(tiny_policy(false), cfg);
    let (a, _) = connect(port);
    let (_b, _) = connect(port);
    let silent: Vec<TcpStream> = (0..150)
        .map(|_| TcpStream::connect(("127.0.0.1", port)).unwrap())
        .collect();
    for _ in 0..5 {
        let (answer, took) = timed_health(port);
        assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
        assert!(took < Duration::from_secs(1), "/healthz took {took:?}");
    }
    // Every silent socket is answered 503 (or dropped), none waits on the server.
    let started = Instant::now();
    for (i, mut s) in silent.into_iter().enumerate() {
        s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
        let mut answer = String::new();
        let _ = s.read_to_string(&mut answer);
        assert!(
            answer.starts_with("HTTP/1.1 503") && answer.contains("connections open"),
            "silent socket {i}: {answer:?}"
        );
    }
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "{:?}",
        started.elapsed()
    );
    assert!(server.stats.busy.load(Ordering::Relaxed) >= 150);
    drop(a);
    let started = Instant::now();
    loop {
        let (s, status) = upgrade_status(TcpStream::connect(("127.0.0.1", port)).unwrap());
        if status.contains(" 101 ") {
            drop(s);
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(2),
            "no slot: {status}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    stop.store(true, Ordering::Relaxed);
    thread.join().unwrap();
}

/// One peer address holds at most `max_per_client` connections (before the fix one client
/// could hold every slot); another address still connects, and health probes from the busy
/// peer are answered.
#[test]
fn one_peer_address_holds_at_most_its_share_of_the_slots() {
    let cfg = ServerConfig {
        n_points: 20,
        max_connections: 8,
        max_per_client: 3,
        ..ServerConfig::new(1, Execution::Chunk)
    };
    let (port, stop, _server, thread) = serve_with(tiny_policy(false), cfg);
    let mine: Vec<_> = (0..3).map(|_| connect(port).0).collect();
    let (_, status) = upgrade_status(TcpStream::connect(("127.0.0.1", port)).unwrap());
    assert!(status.starts_with("HTTP/1.1 503"), "{status}");
    assert!(http_get(port, "/healthz").starts_with("HTTP/1.1 200"));
    let other = Ipv4Addr::new(127, 0, 0, 2);
    let (s, status) = upgrade_status(connect_from(other, port));
    assert!(status.contains(" 101 "), "another peer: {status}");
    drop(s);
    // The 503 says why.
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut answer = String::new();
    s.read_to_string(&mut answer).unwrap();
    assert!(
        answer.contains("3 connections open from 127.0.0.1 (the per-client limit)"),
        "{answer}"
    );
    drop(mine);
    stop.store(true, Ordering::Relaxed);
    thread.join().unwrap();
}

/// A socket that completes the handshake and never asks is closed after the first-request
/// timeout; a client that has asked keeps its connection until the (longer) idle timeout.
#[test]
fn a_socket_that_never_asks_is_closed_before_one_that_has_asked() {
    let cfg = ServerConfig {
        n_points: 20,
        first_request_timeout: Duration::from_millis(300),
        idle_timeout: Duration::from_secs(3),
        ..ServerConfig::new(1, Execution::Chunk)
    };
    let (port, stop, server, thread) = serve_with(tiny_policy(false), cfg);
    let (mut asked, _) = connect(port);
    let (mut silent, _) = connect(port);
    asked
        .send(Message::Binary(client_obs(0, 0).into()))
        .unwrap();
    assert!(reply(&mut asked).is_ok());
    std::thread::sleep(Duration::from_millis(900));
    match silent.read() {
        Ok(Message::Close(Some(f))) => {
            assert_eq!(u16::from(f.code), 1001);
            assert_eq!(f.reason.as_str(), "idle timeout");
        }
        other => panic!("the silent socket must be closed, got {other:?}"),
    }
    assert_eq!(server.stats.idle_closed.load(Ordering::Relaxed), 1);
    asked
        .send(Message::Binary(client_obs(0, 1).into()))
        .unwrap();
    assert!(
        reply(&mut asked).is_ok(),
        "the client that asked keeps its slot"
    );
    drop(asked);
    stop.store(true, Ordering::Relaxed);
    thread.join().unwrap();
}

/// A stop while 6 clients stream requests: before the fix the connections kept being served
/// until a 30 s deadline and were dropped without a close frame. Now each client gets at most
/// the reply to the request it had in flight, then a close frame 1001, `serve` returns within
/// a second or two, and nothing new is accepted.
#[test]
fn a_stop_under_load_closes_every_connection_within_a_second_or_two() {
    let cfg = ServerConfig {
        n_points: 20,
        ..ServerConfig::new(1, Execution::Chunk)
    };
    let (port, stop, server, thread) = serve_with(tiny_policy(true), cfg);
    let stopped = Arc::new(AtomicBool::new(false));
    let after_stop = Arc::new(AtomicUsize::new(0));
    let clients: Vec<_> = (0..6)
        .map(|c| {
            let (stopped, after_stop) = (stopped.clone(), after_stop.clone());
            std::thread::spawn(move || {
                let (mut ws, _) = connect(port);
                for i in 0.. {
                    let late = stopped.load(Ordering::SeqCst);
                    if ws.send(Message::Binary(client_obs(c, i).into())).is_err() {
                        return None;
                    }
                    match ws.read() {
                        Ok(Message::Binary(_)) => {
                            if late {
                                after_stop.fetch_add(1, Ordering::SeqCst);
                            }
                        }
                        Ok(Message::Close(f)) => return f.map(|f| u16::from(f.code)),
                        other => panic!("client {c}: {other:?}"),
                    }
                }
                None
            })
        })
        .collect();
    // Let them stream.
    while server.stats.served.load(Ordering::Relaxed) < 60 {
        std::thread::sleep(Duration::from_millis(5));
    }
    let started = Instant::now();
    stopped.store(true, Ordering::SeqCst);
    stop.store(true, Ordering::SeqCst);
    thread.join().unwrap();
    let took = started.elapsed();
    assert!(
        took < Duration::from_secs(2),
        "serve returned after {took:?}"
    );
    for (c, h) in clients.into_iter().enumerate() {
        assert_eq!(
            h.join().unwrap(),
            Some(1001),
            "client {c}: no close frame 1001"
        );
    }
    // At most the request in flight of each client is answered after the stop.
    let late = after_stop.load(Ordering::SeqCst);
    assert!(late <= 6, "{late} replies after the stop");
    assert!(
        TcpStream::connect(("127.0.0.1", port)).is_err(),
        "still accepting"
    );
}
