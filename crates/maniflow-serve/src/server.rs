//! The WebSocket policy server: one thread per connection, the policy shared behind a mutex,
//! `GET /healthz` on the same port, metadata frame on connect, request/response, and a text frame
//! plus close code 1011 for a request it cannot serve (the server itself keeps running).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::Message;

use maniflow::rollout::EnvObs;
use maniflow::Policy;

use crate::session::{Execution, Session};
use crate::wire::{self, NdArray, WireError};

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Euler steps per inference.
    pub steps: usize,
    /// Chunked or ensembled execution.
    pub execution: Execution,
    /// Largest accepted request in bytes.
    pub max_message_bytes: usize,
    /// Points per cloud the clients send (reported in the metadata; -1: any).
    pub n_points: i64,
}

/// Counters for monitoring and tests.
#[derive(Debug, Default)]
pub struct Stats {
    /// Requests answered with actions.
    pub served: AtomicUsize,
    /// Requests refused (malformed).
    pub refused: AtomicUsize,
    /// Connections accepted.
    pub connections: AtomicUsize,
}

/// A policy behind the openpi protocol.
pub struct PolicyServer {
    policy: Arc<Mutex<Policy>>,
    device: Device,
    cfg: ServerConfig,
    /// Euler steps per inference (starts as `cfg.steps`; see [`PolicyServer::swap`]).
    steps: AtomicUsize,
    /// Counters.
    pub stats: Arc<Stats>,
}

/// Why a request could not be served.
#[derive(Debug, thiserror::Error)]
enum RequestError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("{0}")]
    Shape(String),
    #[error("inference failed: {0}")]
    Policy(#[from] maniflow::Error),
}

impl PolicyServer {
    /// Wraps a policy.
    pub fn new(policy: Policy, device: Device, cfg: ServerConfig) -> Self {
        Self {
            policy: Arc::new(Mutex::new(policy)),
            device,
            steps: AtomicUsize::new(cfg.steps),
            cfg,
            stats: Arc::new(Stats::default()),
        }
    }

    /// Serves `policy` with `steps` Euler steps from now on (connections opened later see them
    /// in their metadata). Periodic evaluation during training swaps in each new EMA policy
    /// instead of restarting the server.
    pub fn swap(&self, policy: Policy, steps: usize) {
        let mut p = self.policy.lock().unwrap_or_else(|e| e.into_inner());
        *p = policy;
        self.steps.store(steps, Ordering::Relaxed);
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        let p = self.policy.lock().unwrap_or_else(|e| e.into_inner());
        let c = &p.config.policy;
        let channels = p
            .normalizer
            .get("point_cloud")
            .map(|n| n.channels())
            .unwrap_or(c.point_channels);
        let n_out = match self.cfg.execution {
            Execution::Chunk => c.executed_actions(),
            Execution::Ensemble { .. } => 1,
        };
        Value::Map(vec![
            ("policy".into(), "maniflow".into()),
            ("name".into(), p.config.name.clone().into()),
            (
                "observation".into(),
                Value::Map(vec![
                    (
                        "point_cloud".into(),
                        Value::Array(vec![self.cfg.n_points.into(), (channels as i64).into()]),
                    ),
                    (
                        "agent_pos".into(),
                        Value::Array(vec![(c.agent_pos_dim as i64).into()]),
                    ),
                ]),
            ),
            ("action_dim".into(), (c.action_dim as i64).into()),
            ("horizon".into(), (c.horizon as i64).into()),
            ("n_action_steps".into(), (c.n_action_steps as i64).into()),
            ("n_obs_steps".into(), (c.n_obs_steps as i64).into()),
            // Requests may carry the whole history, `[n_obs_steps, ...]` per key, oldest first.
            ("accepts_history".into(), true.into()),
            ("actions_per_reply".into(), (n_out as i64).into()),
            (
                "inference_steps".into(),
                (self.steps.load(Ordering::Relaxed) as i64).into(),
            ),
            (
                "execution".into(),
                match self.cfg.execution {
                    Execution::Chunk => "chunk",
                    Execution::Ensemble { .. } => "ensemble",
                }
                .into(),
            ),
        ])
    }

    /// Serves connections from `listener` until `stop` is set (checked between connections).
    pub fn serve(self: Arc<Self>, listener: TcpListener, stop: Arc<AtomicBool>) {
        listener
            .set_nonblocking(true)
            .expect("non-blocking listener");
        while !stop.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((stream, _)) => {
                    let me = self.clone();
                    // A thread that cannot be created (resource limits) drops this connection;
                    // the server keeps accepting.
                    if std::thread::Builder::new()
                        .name("maniflow-conn".into())
                        .spawn(move || me.handle(stream))
                        .is_err()
                    {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    fn handle(&self, stream: TcpStream) {
        let _ = stream.set_nonblocking(false);
        let _ = stream.set_nodelay(true);
        if self.answer_health(&stream) {
            return;
        }
        let ws_cfg = WebSocketConfig::default()
            .max_message_size(Some(self.cfg.max_message_bytes))
            .max_frame_size(Some(self.cfg.max_message_bytes));
        let Ok(mut ws) = tungstenite::accept_with_config(stream, Some(ws_cfg)) else {
            return;
        };
        self.stats.connections.fetch_add(1, Ordering::Relaxed);
        if ws
            .send(Message::Binary(wire::pack(&self.metadata()).into()))
            .is_err()
        {
            return;
        }
        let n_obs = self
            .policy
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .config
            .policy
            .n_obs_steps;
        let mut session = Session::new(n_obs);
        let mut prev_total: Option<f64> = None;
        loop {
            let msg = match ws.read() {
                Ok(m) => m,
                Err(tungstenite::Error::Capacity(e)) => {
                    self.refuse(
                        &mut ws,
                        &format!(
                            "request too large: {e} (limit {} bytes)",
                            self.cfg.max_message_bytes
                        ),
                    );
                    return;
                }
                Err(_) => return,
            };
            let started = Instant::now();
            let bytes = match msg {
                Message::Binary(b) => b,
                Message::Text(_) => {
                    self.refuse(&mut ws, "expected a binary msgpack frame, got a text frame");
                    return;
                }
                Message::Close(_) => return,
                _ => continue,
            };
            match self.infer(&bytes, &mut session) {
                Ok((actions, infer_ms)) => {
                    let mut timing = vec![("infer_ms".into(), Value::F64(infer_ms))];
                    if let Some(p) = prev_total {
                        timing.push(("prev_total_ms".into(), Value::F64(p)));
                    }
                    let reply = Value::Map(vec![
                        ("actions".into(), actions),
                        ("server_timing".into(), Value::Map(timing)),
                    ]);
                    if ws.send(Message::Binary(wire::pack(&reply).into())).is_err() {
                        return;
                    }
                    self.stats.served.fetch_add(1, Ordering::Relaxed);
                    prev_total = Some(started.elapsed().as_secs_f64() * 1e3);
                }
                Err(e) => {
                    self.refuse(&mut ws, &e.to_string());
                    return;
                }
            }
        }
    }

    fn refuse(&self, ws: &mut tungstenite::WebSocket<TcpStream>, message: &str) {
        self.stats.refused.fetch_add(1, Ordering::Relaxed);
        let _ = ws.send(Message::Text(
            format!("maniflow server error: {message}").into(),
        ));
        let _ = ws.close(Some(CloseFrame {
            code: CloseCode::Error,
            reason: "request error".into(),
        }));
        let _ = ws.flush();
    }

    /// Answers `GET /healthz` (without a WebSocket upgrade) and returns true if it did.
    fn answer_health(&self, stream: &TcpStream) -> bool {
        let mut buf = [0u8; 1024];
        let _ = stream.set_read_timeout(Some(Duration::from_secs(10)));
        // The request line may arrive in several TCP segments: peek until the end of the
        // headers (or a full buffer, or 2 s) before deciding what the request is.
        let started = Instant::now();
        let mut n = 0;
        loop {
            match stream.peek(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(k) => n = k,
            }
            let head = &buf[..n];
            let complete = head.windows(4).any(|w| w == b"\r\n\r\n");
            if complete || n == buf.len() || started.elapsed() > Duration::from_secs(2) {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = stream.set_read_timeout(None);
        let head = String::from_utf8_lossy(&buf[..n]).to_ascii_lowercase();
        if head.starts_with("get /healthz") && !head.contains("upgrade: websocket") {
            let mut s = stream;
            let mut sink = vec![0u8; n];
            let _ = s.read(&mut sink);
            let _ = s.write_all(b"HTTP/1.1 200 OK\r\ncontent-type: text/plain\r\ncontent-length: 3\r\nconnection: close\r\n\r\nOK\n");
            return true;
        }
        false
    }

    /// Decodes one observation step, updates the session, runs the policy.
    fn infer(&self, bytes: &[u8], session: &mut Session) -> Result<(Value, f64), RequestError> {
        let req = wire::parse_request(bytes)?;
        let policy = self.policy.lock().unwrap_or_else(|e| e.into_inner());
        let c = &policy.config.policy;
        let channels = policy.normalizer.get("point_cloud")?.channels();
        let pc = NdArray::from_value(
            wire::get(&req, "point_cloud")
                .ok_or_else(|| WireError::Missing("point_cloud".into()))?,
            "point_cloud",
        )?;
        let ap = NdArray::from_value(
            wire::get(&req, "agent_pos").ok_or_else(|| WireError::Missing("agent_pos".into()))?,
            "agent_pos",
        )?;
        let n_obs = c.n_obs_steps;
        let pc_data = pc.to_f32("point_cloud")?;
        let ap_data = ap.to_f32("agent_pos")?;
        // Two request forms: one frame (`[points, C]`, `[D]`), appended to this connection's
        // history; or the whole history (`[n_obs_steps, points, C]`, `[n_obs_steps, D]`, oldest
        // first), which replaces it. A client that plays a chunk open-loop must send the whole
        // history: the frames the policy was trained on are consecutive control steps, and the
        // one-frame form only sees the frames of consecutive requests.
        let frames: Vec<EnvObs> = match (pc.shape.as_slice(), ap.shape.as_slice()) {
            (&[n, ch], &[d]) if ch == channels && n > 0 && d == c.agent_pos_dim => vec![EnvObs {
                point_cloud: pc_data,
                agent_pos: ap_data,
            }],
            (&[h, n, ch], &[h2, d])
                if h == n_obs && h2 == n_obs && ch == channels && n > 0 && d == c.agent_pos_dim =>
            {
                (0..n_obs)
                    .map(|i| EnvObs {
                        point_cloud: pc_data[i * n * ch..(i + 1) * n * ch].to_vec(),
                        agent_pos: ap_data[i * d..(i + 1) * d].to_vec(),
                    })
                    .collect()
            }
            _ => {
                return Err(RequestError::Shape(format!(
                    "`point_cloud` has shape {:?} and `agent_pos` {:?}; expected one frame \
                     ([points, {channels}] and [{d}]) or the whole history \
                     ([{n_obs}, points, {channels}] and [{n_obs}, {d}], oldest first)",
                    pc.shape,
                    ap.shape,
                    d = c.agent_pos_dim
                )))
            }
        };
        let n_points = frames[0].point_cloud.len() / channels;
        if frames.len() == 1 {
            if let Some(prev) = session.history.latest() {
                let n_prev = prev.point_cloud.len() / channels;
                if n_prev != n_points {
                    return Err(RequestError::Shape(format!(
                        "`point_cloud` has {n_points} points, earlier steps of this connection had {n_prev}"
                    )));
                }
            }
            session.history.extend(frames);
        } else {
            session.history.replace(frames);
        }
        let t0 = Instant::now();
        let input = session.history.to_observation(channels);
        let seed = session.step.wrapping_mul(0x9E37_79B9).wrapping_add(17);
        let pred = policy.predict(
            &input,
            None,
            self.steps.load(Ordering::Relaxed),
            seed,
            &self.device,
        )?;
        let infer_ms = t0.elapsed().as_secs_f64() * 1e3;
        let a = c.action_dim;
        let value = match self.cfg.execution {
            Execution::Chunk => {
                session.step += pred.action.shape[1] as u64;
                wire::f32_array(&pred.action.shape[1..], &pred.action.data)
            }
            Execution::Ensemble { k } => {
                let start = c.n_obs_steps - 1;
                let chunk: Vec<Vec<f32>> = pred
                    .action_pred
                    .data
                    .chunks(a)
                    .skip(start)
                    .map(|x| x.to_vec())
                    .collect();
                session.ensembler.add(session.step, chunk);
                let act = session
                    .ensembler
                    .action(session.step, k)
                    .expect("the newest chunk covers the current step");
                session.step += 1;
                wire::f32_array(&[1, a], &act)
            }
        };
        Ok((value, infer_ms))
    }
}
