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

use maniflow::features::FeatureKind;
use maniflow::rollout::EnvObs;
use maniflow::weights::HostTensor;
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
        let n_out = match self.cfg.execution {
            Execution::Chunk => c.executed_actions(),
            Execution::Ensemble { .. } => 1,
        };
        // Every declared feature with the frame shape a request must send (point clouds with
        // the advertised point count; the policy takes any).
        let observation = p
            .features()
            .iter()
            .map(|f| {
                let mut shape: Vec<Value> = p
                    .input_feature(f)
                    .shape
                    .iter()
                    .map(|&d| (d as i64).into())
                    .collect();
                if f.kind == FeatureKind::PointCloud && f.shape[0] == 0 {
                    shape[0] = self.cfg.n_points.into();
                }
                (Value::from(f.name.as_str()), Value::Array(shape))
            })
            .collect();
        Value::Map(vec![
            ("policy".into(), "maniflow".into()),
            ("name".into(), p.config.name.clone().into()),
            ("observation".into(), Value::Map(observation)),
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
        let n_obs = c.n_obs_steps;
        // Two request forms: one frame per feature (e.g. `[points, C]`, `[D]`), appended to
        // this connection's history; or the whole history (`[n_obs_steps, ...]` per feature,
        // oldest first), which replaces it. A client that plays a chunk open-loop must send the
        // whole history: the frames the policy was trained on are consecutive control steps,
        // and the one-frame form only sees the frames of consecutive requests.
        let mut frames: Vec<EnvObs> = Vec::new();
        let mut form: Option<(usize, String)> = None;
        for f in policy.features().iter() {
            let want = policy.input_feature(f);
            let arr = NdArray::from_value(
                wire::get(&req, &f.name).ok_or_else(|| WireError::Missing(f.name.clone()))?,
                &f.name,
            )?;
            let data = arr.to_f32(&f.name)?;
            let (n, frame) = if want.check_frame_shape(&arr.shape).is_ok() {
                (1, arr.shape.clone())
            } else if arr.shape.len() == want.shape.len() + 1
                && arr.shape[0] == n_obs
                && want.check_frame_shape(&arr.shape[1..]).is_ok()
            {
                (n_obs, arr.shape[1..].to_vec())
            } else {
                let mut history = want.shape_text();
                history.insert_str(1, &format!("{n_obs}, "));
                return Err(RequestError::Shape(format!(
                    "`{}` has shape {:?}; expected one frame {} or the whole history {history} \
                     (oldest first)",
                    f.name,
                    arr.shape,
                    want.shape_text()
                )));
            };
            match &form {
                Some((m, other)) if *m != n => {
                    return Err(RequestError::Shape(format!(
                        "`{}` sends {n} frame(s) but `{other}` {m}; send one frame of every \
                         feature or the whole history of every feature",
                        f.name
                    )))
                }
                Some(_) => {}
                None => {
                    form = Some((n, f.name.clone()));
                    frames = vec![EnvObs::default(); n];
                }
            }
            let len: usize = frame.iter().product();
            for (i, obs) in frames.iter_mut().enumerate() {
                obs.features.insert(
                    f.name.clone(),
                    HostTensor::new(frame.clone(), data[i * len..(i + 1) * len].to_vec()),
                );
            }
        }
        if frames.len() == 1 {
            if let Some(prev) = session.history.latest() {
                for (name, t) in &frames[0].features {
                    if let Some(p) = prev.get(name).filter(|p| p.shape != t.shape) {
                        return Err(RequestError::Shape(format!(
                            "`{name}` has shape {:?}, earlier steps of this connection had {:?}",
                            t.shape, p.shape
                        )));
                    }
                }
            }
            session.history.extend(frames);
        } else {
            session.history.replace(frames);
        }
        let t0 = Instant::now();
        let input = session.history.to_observation();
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
