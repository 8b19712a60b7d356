//! Who gets a connection slot. A new connection is admitted while fewer than the cap are open
//! and its peer address holds fewer than the per-client limit; otherwise it goes to the waiting
//! room, which the accept loop polls without blocking: a `GET /healthz` or `/metrics` that
//! arrives there is answered, anything else (or nothing, within [`WAIT`]) gets HTTP 503. No
//! client can hold the accept loop, and the waiting room is bounded so that silent sockets cannot
//! take every file descriptor.

use std::collections::{HashMap, VecDeque};
use std::io::Read;
use std::net::{IpAddr, TcpStream};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::http::{self, Request, HEAD_BYTES};
use crate::metrics::Metrics;

/// How long a refused connection may take to send its request head (a health probe sends it at
/// once; a silent socket is answered 503 after this).
pub(crate) const WAIT: Duration = Duration::from_millis(200);

/// Open connections per peer address, shared by the accept loop and the connection threads.
#[derive(Debug, Default)]
pub(crate) struct PeerTable {
    open: Mutex<HashMap<IpAddr, usize>>,
}

/// A peer's claim on one of its connection slots; dropping it gives the slot back.
#[derive(Debug)]
pub(crate) struct PeerSlot {
    table: Arc<PeerTable>,
    peer: IpAddr,
}

impl PeerTable {
    /// A slot for `peer` if it holds fewer than `limit` connections.
    pub(crate) fn claim(self: &Arc<Self>, peer: IpAddr, limit: usize) -> Option<PeerSlot> {
        let peer = peer.to_canonical();
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        let n = open.entry(peer).or_insert(0);
        if *n >= limit {
            return None;
        }
        *n += 1;
        Some(PeerSlot {
            table: self.clone(),
            peer,
        })
    }

    /// Connections `peer` holds.
    #[cfg(test)]
    pub(crate) fn open(&self, peer: IpAddr) -> usize {
        let open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        open.get(&peer.to_canonical()).copied().unwrap_or(0)
    }
}

impl Drop for PeerSlot {
    fn drop(&mut self) {
        let mut open = self.table.open.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = open.get_mut(&self.peer) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.peer);
            }
        }
    }
}

/// A refused connection waiting for its request head.
struct Waiting {
    stream: TcpStream,
    since: Instant,
    /// Why it was refused (the 503 body).
    reason: String,
}

/// The refused connections the accept loop answers, oldest first, at most `limit`.
pub(crate) struct WaitingRoom {
    queue: VecDeque<Waiting>,
    limit: usize,
}

impl WaitingRoom {
    /// An empty room for at most `limit` connections (at least 1).
    pub(crate) fn new(limit: usize) -> Self {
        Self {
            queue: VecDeque::new(),
            limit: limit.max(1),
        }
    }

    /// Connections waiting.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.queue.len()
    }

    /// Adds a refused connection; when the room is full the oldest is answered 503 at once.
    pub(crate) fn push(&mut self, stream: TcpStream, reason: String, stats: &Metrics) {
        if stream.set_nonblocking(true).is_err() {
            return;
        }
        if self.queue.len() >= self.limit {
            self.refuse_oldest(stats);
        }
        self.queue.push_back(Waiting {
            stream,
            since: Instant::now(),
            reason,
        });
    }

    /// Answers the oldest waiting connection with 503 without reading its request (frees a
    /// descriptor when the process has none left). False if the room was empty.
    pub(crate) fn refuse_oldest(&mut self, stats: &Metrics) -> bool {
        match self.queue.pop_front() {
            Some(w) => {
                refuse(&w.stream, &w.reason, stats);
                true
            }
            None => false,
        }
    }

    /// Looks at every waiting connection once, without blocking: answers those whose request
    /// head has arrived (health and metrics as usual, anything else 503) or whose [`WAIT`] is
    /// over (503), and drops those the client closed.
    pub(crate) fn poll(&mut self, stats: &Metrics) {
        let mut buf = [0u8; HEAD_BYTES];
        self.queue.retain(|w| {
            let head = match w.stream.peek(&mut buf) {
                Ok(0) => return false,
                Ok(n) => &buf[..n],
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => &buf[..0],
                Err(_) => return false,
            };
            let late = w.since.elapsed() >= WAIT;
            if !http::head_complete(head) && !late {
                return true;
            }
            let request = http::classify(head);
            // Take the head off the socket first: closing it with unread bytes would reset the
            // connection and could lose the answer.
            let mut sink = [0u8; HEAD_BYTES];
            let _ = (&w.stream).read(&mut sink[..head.len()]);
            match request {
                Request::Health => http::respond(&w.stream, "200 OK", "", "OK\n"),
                Request::Metrics => http::respond(&w.stream, "200 OK", "", &stats.render()),
                Request::Upgrade | Request::Other => refuse(&w.stream, &w.reason, stats),
            }
            false
        });
    }

    /// Answers every waiting connection 503 (the server is stopping).
    pub(crate) fn refuse_all(&mut self, stats: &Metrics) {
        while self.refuse_oldest(stats) {}
    }
}

/// HTTP 503 with `reason`, counted as busy.
fn refuse(stream: &TcpStream, reason: &str, stats: &Metrics) {
    stats
        .busy
        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    http::respond(
        stream,
        "503 Service Unavailable",
        "retry-after: 1\r\n",
        &format!("maniflow server busy: {reason}\n"),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::net::{Ipv4Addr, Ipv6Addr, TcpListener};

    #[test]
    fn peers_hold_at_most_their_limit_and_slots_come_back_on_drop() {
        let table = Arc::new(PeerTable::default());
        let a = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1));
        let b = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 2));
        let first = table.claim(a, 2).unwrap();
        let _second = table.claim(a, 2).unwrap();
        assert!(
            table.claim(a, 2).is_none(),
            "a third slot for the same peer"
        );
        // The IPv4-mapped IPv6 form of `a` is the same peer.
        let mapped = IpAddr::V6(Ipv4Addr::new(10, 0, 0, 1).to_ipv6_mapped());
        assert!(table.claim(mapped, 2).is_none());
        assert!(
            table.claim(b, 2).is_some(),
            "another peer is not limited by a"
        );
        drop(first);
        assert_eq!(table.open(a), 1);
        assert!(table.claim(a, 2).is_some());
        assert_eq!(table.open(IpAddr::V6(Ipv6Addr::LOCALHOST)), 0);
    }

    /// A client's end and the server's end of one loopback connection.
    fn pair(listener: &TcpListener) -> (TcpStream, TcpStream) {
        let client = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        let (server, _) = listener.accept().unwrap();
        (client, server)
    }

    fn answer(mut client: TcpStream) -> String {
        client
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        let mut out = String::new();
        let _ = client.read_to_string(&mut out);
        out
    }

    #[test]
    fn the_waiting_room_answers_probes_at_once_and_silence_after_the_wait_without_blocking() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let stats = Metrics::default();
        let mut room = WaitingRoom::new(8);
        let (silent, s1) = pair(&listener);
        let (mut probe, s2) = pair(&listener);
        room.push(s1, "full".into(), &stats);
        room.push(s2, "full".into(), &stats);
        probe
            .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let started = Instant::now();
        room.poll(&stats);
        assert!(
            started.elapsed() < Duration::from_millis(50),
            "poll blocked"
        );
        assert_eq!(
            room.len(),
            1,
            "the probe is answered, the silent socket waits"
        );
        assert!(answer(probe).starts_with("HTTP/1.1 200"));
        std::thread::sleep(WAIT);
        room.poll(&stats);
        assert_eq!(room.len(), 0);
        let a = answer(silent);
        assert!(a.starts_with("HTTP/1.1 503") && a.contains("full"), "{a}");
        assert_eq!(stats.busy.load(std::sync::atomic::Ordering::Relaxed), 1);
    }

    #[test]
    fn a_full_waiting_room_refuses_its_oldest_connection_at_once() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let stats = Metrics::default();
        let mut room = WaitingRoom::new(2);
        let clients: Vec<TcpStream> = (0..3)
            .map(|_| {
                let (c, s) = pair(&listener);
                room.push(s, "full".into(), &stats);
                c
            })
            .collect();
        assert_eq!(room.len(), 2);
        let mut clients = clients.into_iter();
        assert!(answer(clients.next().unwrap()).starts_with("HTTP/1.1 503"));
        room.refuse_all(&stats);
        assert_eq!(room.len(), 0);
        for c in clients {
            assert!(answer(c).starts_with("HTTP/1.1 503"));
        }
    }
}
