//! The WebSocket policy server. Connection threads (at most `max_connections`, at most
//! `max_per_client` per peer address) decode requests and keep each client's observation
//! history; one inference thread runs the requests that arrive within a short window as one
//! batch ([`crate::batcher`]). `GET /healthz` and `GET /metrics` (Prometheus text) answer on the
//! same port, also when every slot is taken ([`crate::admission`]). A malformed request gets a
//! text frame and close code 1011; a full queue or connection table gets a "busy" answer;
//! silent connections are closed after a timeout; once the stop flag is set,
//! [`PolicyServer::serve`] stops accepting at once, lets every connection finish the request it
//! is in and close with code 1001, and returns.

use std::io::{Read, Write};
use std::net::{IpAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::Message;

use maniflow::features::{Feature, Transport};
use maniflow::rollout::EnvObs;
use maniflow::weights::HostTensor;
use maniflow::Policy;

use crate::admission::{PeerSlot, PeerTable, WaitingRoom};
use crate::batcher::{BatchConfig, Batcher, SubmitError, Timing};
use crate::http::{self, Request, HEAD_BYTES};
use crate::metrics::Metrics;
use crate::realtime::RealtimeSchema;
use crate::session::{Execution, Session};
use crate::wire::{self, NdArray, RequestOptions, WireError};

/// How often an idle connection thread wakes up to check the stop flag and its idle time.
const POLL: Duration = Duration::from_millis(100);
/// File descriptors kept free for the listener, health checks and the process's own files when
/// the connection cap is derived from the descriptor limit.
const RESERVED_FDS: usize = 16;
/// Most refused connections waiting for their request head at once (fewer under a low
/// descriptor limit).
const MAX_WAITING: usize = 64;
/// How long [`PolicyServer::serve`] waits, after the stop, for connections to finish their
/// requests before it returns anyway.
const STOP_GRACE: Duration = Duration::from_secs(5);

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
    /// Dynamic batching of inference.
    pub batch: BatchConfig,
    /// Most open WebSocket connections (also capped by the process's descriptor limit); more
    /// are answered with HTTP 503.
    pub max_connections: usize,
    /// Most open connections from one peer address (a quarter of the default cap: one client
    /// that opens sockets and goes silent cannot take every slot).
    pub max_per_client: usize,
    /// Time a new connection has to complete its HTTP / WebSocket handshake.
    pub handshake_timeout: Duration,
    /// Time a connection has, after the handshake, to send its first request (a client builds
    /// its environment in a few seconds; a socket that never asks is closed, code 1001).
    pub first_request_timeout: Duration,
    /// A connection that has sent requests and then none for this long is closed (close code
    /// 1001). A control loop asks several times a second; an operator resetting a scene
    /// between episodes pauses for minutes at most.
    pub idle_timeout: Duration,
    /// Most sampling steps a request may ask for (`num_steps`).
    pub max_request_steps: usize,
    /// The robot's control rate in Hz, said in the metadata (`fps`) so a client can convert
    /// its latency to a delay in control steps; `None` when unknown.
    pub fps: Option<f64>,
}

impl ServerConfig {
    /// Settings with the default limits: 16 MiB requests, batches of up to 64 requests within
    /// 2 ms, 256 connections (64 per peer address), a 10 s handshake, 30 s to the first request
    /// and a 5 min idle timeout.
    pub fn new(steps: usize, execution: Execution) -> Self {
        Self {
            steps,
            execution,
            max_message_bytes: 16 << 20,
            n_points: -1,
            batch: BatchConfig::default(),
            max_connections: 256,
            max_per_client: 64,
            handshake_timeout: Duration::from_secs(10),
            first_request_timeout: Duration::from_secs(30),
            idle_timeout: Duration::from_secs(300),
            max_request_steps: 100,
            fps: None,
        }
    }
}

/// What a request must hold, from the served policy (kept beside it so that decoding needs no
/// lock on the policy while a batch runs).
#[derive(Debug, Clone)]
struct Schema {
    /// Every feature as a request sends it ([`Policy::input_feature`]).
    features: Vec<Feature>,
    n_obs_steps: usize,
    action_dim: usize,
    /// The features sent as text (a language policy's instruction): openpi's `prompt`.
    texts: Vec<String>,
    /// The step counts a request may ask for (`num_steps`): those the objective samples with,
    /// up to the server's bound.
    allowed_steps: Vec<usize>,
    /// What a committed prefix may be (`prev_actions`, `delay`, `realtime`).
    realtime: RealtimeSchema,
}

impl Schema {
    fn of(policy: &Policy, max_request_steps: usize) -> Self {
        let features = policy.features();
        let objective = policy.config.objective.build();
        Self {
            allowed_steps: (1..=max_request_steps)
                .filter(|&n| objective.check_steps(n).is_ok())
                .collect(),
            texts: features.texts().map(|f| f.name.clone()).collect(),
            features: features
                .iter()
                .filter(|f| f.kind.spec().transport() == Transport::Tensor)
                .map(|f| policy.input_feature(f))
                .collect(),
            n_obs_steps: policy.config.policy.n_obs_steps,
            action_dim: policy.config.policy.action_dim,
            realtime: RealtimeSchema::of(policy),
        }
    }
}

/// A policy behind the openpi protocol.
pub struct PolicyServer {
    policy: Arc<RwLock<Policy>>,
    schema: RwLock<Schema>,
    cfg: ServerConfig,
    /// Euler steps per inference (starts as `cfg.steps`; see [`PolicyServer::swap`]).
    steps: Arc<AtomicUsize>,
    batcher: Batcher,
    /// Open connections per peer address.
    peers: Arc<PeerTable>,
    /// Counters (also on `GET /metrics`).
    pub stats: Arc<Metrics>,
}

/// Why a request could not be served.
#[derive(Debug, thiserror::Error)]
enum RequestError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("{0}")]
    Shape(String),
    #[error(transparent)]
    Submit(#[from] SubmitError),
    /// A per-request setting is wrong; the connection keeps serving.
    #[error("{0}")]
    Option(WireError),
}

/// A served request: the reply's actions, where its time went, the client's timestamp.
struct Served {
    actions: Value,
    timing: Timing,
    timestamp: Option<f64>,
}

impl PolicyServer {
    /// Wraps a policy and starts its inference thread.
    pub fn new(policy: Policy, device: Device, cfg: ServerConfig) -> Self {
        let schema = RwLock::new(Schema::of(&policy, cfg.max_request_steps));
        let policy = Arc::new(RwLock::new(policy));
        let steps = Arc::new(AtomicUsize::new(cfg.steps));
        let stats = Arc::new(Metrics::default());
        let batcher = Batcher::start(
            policy.clone(),
            steps.clone(),
            device,
            cfg.batch,
            stats.clone(),
        );
        Self {
            policy,
            schema,
            cfg,
            steps,
            batcher,
            peers: Arc::default(),
            stats,
        }
    }

    /// Serves `policy` with `steps` Euler steps from now on (connections opened later see them
    /// in their metadata). Periodic evaluation during training swaps in each new EMA policy
    /// instead of restarting the server.
    pub fn swap(&self, policy: Policy, steps: usize) {
        let mut p = self.policy.write().unwrap_or_else(|e| e.into_inner());
        *self.schema.write().unwrap_or_else(|e| e.into_inner()) =
            Schema::of(&policy, self.cfg.max_request_steps);
        *p = policy;
        self.steps.store(steps, Ordering::Relaxed);
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        let p = self.policy.read().unwrap_or_else(|e| e.into_inner());
        let c = &p.config.policy;
        let n_out = match self.cfg.execution {
            Execution::Chunk => c.executed_actions(),
            Execution::Ensemble { .. } => 1,
        };
        // Every declared feature with the frame shape a request must send (point clouds with
        // the advertised point count; the policy takes any).
        let features = p.features();
        let requires_prompt = features.texts().next().is_some();
        let observation = features
            .iter()
            .filter(|f| f.kind.spec().transport() == Transport::Tensor)
            .map(|f| {
                let input = p.input_feature(f);
                let mut shape: Vec<Value> =
                    input.shape.iter().map(|&d| (d as i64).into()).collect();
                if f.kind.spec().any_length() && input.shape[0] == 0 {
                    shape[0] = self.cfg.n_points.into();
                }
                (Value::from(f.name.as_str()), Value::Array(shape))
            })
            .collect();
        // Features sent as depth images: the camera the server back-projects them with.
        let depth_cameras: Vec<(Value, Value)> = features
            .iter()
            .filter_map(|f| f.camera.as_ref().map(|c| (f.name.as_str(), c)))
            .map(|(name, c)| (Value::from(name), camera_value(c)))
            .collect();
        Value::Map(
            [
                ("policy".into(), "maniflow".into()),
                ("name".into(), p.config.name.clone().into()),
                ("observation".into(), Value::Map(observation)),
                // `observation.<name>` of these is a depth image `[height, width]` in
                // `depth_unit`; the server builds the cloud (back-projection, crop, FPS).
                ("depth_cameras".into(), Value::Map(depth_cameras)),
                ("action_dim".into(), (c.action_dim as i64).into()),
                ("horizon".into(), (c.horizon as i64).into()),
                ("n_action_steps".into(), (c.n_action_steps as i64).into()),
                ("n_obs_steps".into(), (c.n_obs_steps as i64).into()),
                // Requests may carry the whole history, `[n_obs_steps, ...]` per key, oldest first.
                ("accepts_history".into(), true.into()),
                // A language-conditioned policy reads the openpi `prompt` string as its instruction.
                ("requires_prompt".into(), requires_prompt.into()),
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
                // Per-request settings: `num_steps` (one of `allowed_num_steps`), `seed` (this
                // request's noise), `timestamp` (echoed in the reply).
                (
                    "request_options".into(),
                    Value::Array(
                        [
                            "num_steps",
                            "seed",
                            "timestamp",
                            "full_chunk",
                            "prev_actions",
                            "delay",
                            "realtime",
                        ]
                        .map(Value::from)
                        .to_vec(),
                    ),
                ),
                // The robot's control rate, when the server was told it (`serve --fps`).
                ("fps".into(), self.cfg.fps.map_or(Value::Nil, Value::F64)),
                // Actions of a `full_chunk` reply: the chunk from the observation's time on.
                (
                    "chunk_length".into(),
                    ((c.horizon - c.n_obs_steps + 1) as i64).into(),
                ),
                (
                    "allowed_num_steps".into(),
                    Value::Array(
                        self.schema()
                            .allowed_steps
                            .iter()
                            .map(|&n| (n as i64).into())
                            .collect(),
                    ),
                ),
            ]
            .into_iter()
            // Real-time chunking with a committed prefix: `realtime_modes`, `max_delay`.
            .chain(self.schema().realtime.metadata())
            .collect(),
        )
    }

    /// Serves connections from `listener` until `stop` is set; then stops accepting at once,
    /// lets the open connections finish the request they are in (each closes with code 1001)
    /// and returns once they are closed (at most [`STOP_GRACE`] after the stop).
    ///
    /// The loop never waits on a client: connections over the cap or the per-client limit go
    /// to a [`WaitingRoom`] it polls, and when the process runs out of descriptors the oldest
    /// waiting connection is answered to free one.
    pub fn serve(self: Arc<Self>, listener: TcpListener, stop: Arc<AtomicBool>) {
        listener
            .set_nonblocking(true)
            .expect("non-blocking listener");
        let fds = descriptor_budget();
        let cap = self.cfg.max_connections.min(fds);
        // Under a low descriptor limit the waiting room takes what the open slots leave.
        let mut waiting =
            WaitingRoom::new(MAX_WAITING.min((fds - cap).saturating_add(RESERVED_FDS / 2)));
        while !stop.load(Ordering::Relaxed) {
            let mut accepted = false;
            loop {
                match listener.accept() {
                    Ok((stream, peer)) => {
                        accepted = true;
                        self.admit(stream, peer.ip(), cap, &mut waiting, &stop);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    Err(e) => {
                        // Out of descriptors: answer a waiting connection to free one; other
                        // transient failures: wait, keep serving.
                        let out_of_fds =
                            matches!(e.raw_os_error(), Some(libc::EMFILE | libc::ENFILE));
                        if !(out_of_fds && waiting.refuse_oldest(&self.stats)) {
                            std::thread::sleep(Duration::from_millis(20));
                        }
                        break;
                    }
                }
            }
            waiting.poll(&self.stats);
            if !accepted {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        drop(listener);
        waiting.refuse_all(&self.stats);
        let deadline = Instant::now() + STOP_GRACE;
        while self.stats.active.load(Ordering::SeqCst) > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Gives a new connection from `peer` its thread, or sends it to the waiting room when the
    /// server holds `cap` connections or `peer` its per-client limit.
    fn admit(
        self: &Arc<Self>,
        stream: TcpStream,
        peer: IpAddr,
        cap: usize,
        waiting: &mut WaitingRoom,
        stop: &Arc<AtomicBool>,
    ) {
        let _ = stream.set_nonblocking(false);
        let _ = stream.set_nodelay(true);
        if self.stats.active.load(Ordering::SeqCst) >= cap {
            let reason = format!("{cap} connections open (the limit)");
            return waiting.push(stream, reason, &self.stats);
        }
        let limit = self.cfg.max_per_client;
        let Some(slot) = self.peers.claim(peer, limit) else {
            let reason = format!("{limit} connections open from {peer} (the per-client limit)");
            return waiting.push(stream, reason, &self.stats);
        };
        self.stats.active.fetch_add(1, Ordering::SeqCst);
        let (me, stop) = (self.clone(), stop.clone());
        // A thread that cannot be created (resource limits) drops this connection; the server
        // keeps accepting.
        if std::thread::Builder::new()
            .name("maniflow-conn".into())
            .spawn(move || {
                me.handle(stream, &stop, slot);
                me.stats.active.fetch_sub(1, Ordering::SeqCst);
            })
            .is_err()
        {
            self.stats.active.fetch_sub(1, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Runs one connection: health and metrics answers, or the WebSocket session, until the
    /// client leaves, a request is refused, the connection idles out or the server stops.
    /// `_slot` holds the peer's slot until the connection ends.
    fn handle(&self, stream: TcpStream, stop: &Arc<AtomicBool>, _slot: PeerSlot) {
        let timeout = self.cfg.handshake_timeout;
        let deadline = Instant::now() + timeout;
        let _ = stream.set_write_timeout(Some(timeout));
        if self.answer_http(&stream, timeout.min(Duration::from_secs(2)), stop) {
            return;
        }
        let ws_cfg = WebSocketConfig::default()
            .max_message_size(Some(self.cfg.max_message_bytes))
            .max_frame_size(Some(self.cfg.max_message_bytes));
        let conn = Connection {
            tcp: stream,
            handshake_deadline: Some(deadline),
            stop: stop.clone(),
        };
        let Ok(mut ws) = tungstenite::accept_with_config(conn, Some(ws_cfg)) else {
            return;
        };
        ws.get_mut().handshake_deadline = None;
        let _ = ws.get_ref().tcp.set_read_timeout(Some(POLL));
        self.stats.connections.fetch_add(1, Ordering::Relaxed);
        if ws
            .send(Message::Binary(wire::pack(&self.metadata()).into()))
            .is_err()
        {
            return;
        }
        let n_obs = self.schema().n_obs_steps;
        let mut session = Session::new(n_obs);
        let mut prev_total: Option<f64> = None;
        let mut last_request = Instant::now();
        let mut asked = false;
        loop {
            // The stop is seen between requests, also under a steady stream of them.
            if stop.load(Ordering::Relaxed) {
                close(&mut ws, CloseCode::Away, "server shutting down");
                return;
            }
            let msg = match ws.read() {
                Ok(m) => m,
                Err(tungstenite::Error::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    // (The stop is checked at the top of the loop.)
                    let limit = if asked {
                        self.cfg.idle_timeout
                    } else {
                        self.cfg.first_request_timeout
                    };
                    if last_request.elapsed() >= limit {
                        self.stats.idle_closed.fetch_add(1, Ordering::Relaxed);
                        close(&mut ws, CloseCode::Away, "idle timeout");
                        return;
                    }
                    continue;
                }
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
            last_request = started;
            asked = true;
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
                Ok(served) => {
                    let mut timing = vec![
                        ("infer_ms".into(), Value::F64(served.timing.infer_ms)),
                        ("queue_ms".into(), Value::F64(served.timing.queue_ms)),
                    ];
                    if let Some(p) = prev_total {
                        timing.push(("prev_total_ms".into(), Value::F64(p)));
                    }
                    let mut fields = vec![
                        ("actions".into(), served.actions),
                        ("server_timing".into(), Value::Map(timing)),
                    ];
                    if let Some(t) = served.timestamp {
                        fields.push(("timestamp".into(), Value::F64(t)));
                    }
                    let reply = Value::Map(fields);
                    if ws.send(Message::Binary(wire::pack(&reply).into())).is_err() {
                        return;
                    }
                    self.stats.served.fetch_add(1, Ordering::Relaxed);
                    self.stats.latency(started.elapsed());
                    prev_total = Some(started.elapsed().as_secs_f64() * 1e3);
                }
                // A wrong per-request setting, or back-pressure: said in a text frame, and the
                // client may go on (or retry) on this connection.
                Err(
                    e @ (RequestError::Option(_) | RequestError::Submit(SubmitError::Busy { .. })),
                ) => {
                    let counter = match e {
                        RequestError::Option(_) => &self.stats.refused,
                        _ => &self.stats.busy,
                    };
                    counter.fetch_add(1, Ordering::Relaxed);
                    let text = format!("maniflow server error: {e}");
                    if ws.send(Message::Text(text.into())).is_err() {
                        return;
                    }
                }
                Err(e) => {
                    self.refuse(&mut ws, &e.to_string());
                    return;
                }
            }
        }
    }

    fn schema(&self) -> Schema {
        self.schema
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    fn refuse(&self, ws: &mut tungstenite::WebSocket<Connection>, message: &str) {
        self.stats.refused.fetch_add(1, Ordering::Relaxed);
        let _ = ws.send(Message::Text(
            format!("maniflow server error: {message}").into(),
        ));
        close(ws, CloseCode::Error, "request error");
    }

    /// Answers `GET /healthz` and `GET /metrics` (without a WebSocket upgrade) and returns
    /// true if it did, or if the server stopped before the request head arrived. Waits at most
    /// `wait` for the request head.
    fn answer_http(&self, stream: &TcpStream, wait: Duration, stop: &AtomicBool) -> bool {
        let mut buf = [0u8; HEAD_BYTES];
        let _ = stream.set_read_timeout(Some(POLL.min(wait)));
        // The request line may arrive in several TCP segments: peek until the end of the
        // headers (or a full buffer, or `wait`) before deciding what the request is.
        let started = Instant::now();
        let mut n = 0;
        loop {
            match stream.peek(&mut buf) {
                Ok(0) => break,
                Ok(k) => n = k,
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => break,
            }
            if stop.load(Ordering::Relaxed) {
                return true;
            }
            if http::head_complete(&buf[..n]) || started.elapsed() > wait {
                break;
            }
            if n > 0 {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        let body = match http::classify(&buf[..n]) {
            Request::Health => "OK\n".to_string(),
            Request::Metrics => self.stats.render(),
            Request::Upgrade | Request::Other => return false,
        };
        let mut sink = vec![0u8; n];
        let _ = (&*stream).read(&mut sink);
        http::respond(stream, "200 OK", "", &body);
        true
    }

    /// Decodes one observation step, updates the session, runs the policy (batched with the
    /// other connections' requests).
    fn infer(&self, bytes: &[u8], session: &mut Session) -> Result<Served, RequestError> {
        let req = wire::parse_request(bytes)?;
        let schema = self.schema();
        // Per-request settings are checked before anything of the session changes.
        let options = wire::options(&req).map_err(RequestError::Option)?;
        check_steps(&options, &schema)?;
        let committed = schema
            .realtime
            .committed(&req)
            .map_err(RequestError::Option)?;
        if committed.is_some() && matches!(self.cfg.execution, Execution::Ensemble { .. }) {
            return Err(RequestError::Option(WireError::BadArray {
                key: "prev_actions".into(),
                reason: "this server ensembles chunks into one action per request \
                         (`--execution ensemble`); serve with `--execution chunk` to continue \
                         committed actions"
                    .into(),
            }));
        }
        if options.full_chunk && matches!(self.cfg.execution, Execution::Ensemble { .. }) {
            return Err(RequestError::Option(WireError::BadArray {
                key: "full_chunk".into(),
                reason: "this server ensembles chunks into one action per request \
                         (`--execution ensemble`); serve with `--execution chunk`"
                    .into(),
            }));
        }
        let n_obs = schema.n_obs_steps;
        // Two request forms: one frame per feature (e.g. `[points, C]`, `[D]`), appended to
        // this connection's history; or the whole history (`[n_obs_steps, ...]` per feature,
        // oldest first), which replaces it. A client that plays a chunk open-loop must send the
        // whole history: the frames the policy was trained on are consecutive control steps,
        // and the one-frame form only sees the frames of consecutive requests.
        let mut frames: Vec<EnvObs> = Vec::new();
        let mut form: Option<(usize, String)> = None;
        for want in &schema.features {
            let name = &want.name;
            let arr = NdArray::from_value(
                wire::get(&req, name).ok_or_else(|| WireError::Missing(name.clone()))?,
                name,
            )?;
            // The shape is checked before the values are converted (a wrong shape costs nothing).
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
                    "`{name}` has shape {:?}; expected one frame {} or the whole history \
                     {history} (oldest first)",
                    arr.shape,
                    want.shape_text()
                )));
            };
            let data = arr.to_f32(name)?;
            match &form {
                Some((m, other)) if *m != n => {
                    return Err(RequestError::Shape(format!(
                        "`{name}` sends {n} frame(s) but `{other}` {m}; send one frame of every \
                         feature or the whole history of every feature"
                    )))
                }
                Some(_) => {}
                None => {
                    form = Some((n, name.clone()));
                    frames = vec![EnvObs::default(); n];
                }
            }
            let len: usize = frame.iter().product();
            for (i, obs) in frames.iter_mut().enumerate() {
                obs.features.insert(
                    name.clone(),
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
        if let Some(feature) = schema.texts.first() {
            match wire::prompt(&req)? {
                Some(p) => session.prompt = Some(p),
                None if session.prompt.is_some() => {}
                None => {
                    return Err(RequestError::Shape(format!(
                        "missing key `prompt`: this policy is language-conditioned (feature \
                         `{feature}`); send the instruction as a string"
                    )))
                }
            }
        }
        let mut input = session.history.to_observation();
        if let Some(prompt) = &session.prompt {
            for name in &schema.texts {
                input = input.with_text(name.clone(), prompt.clone());
            }
        }
        let seed = options
            .seed
            .unwrap_or_else(|| session.step.wrapping_mul(0x9E37_79B9).wrapping_add(17));
        let (pred, timing) = self
            .batcher
            .predict(input, seed, options.num_steps, committed)?;
        let a = schema.action_dim;
        let value = match self.cfg.execution {
            Execution::Chunk if options.full_chunk => {
                // Every action from the observation's time on; the client says how many it ran
                // by the history it sends next, so the noise sequence advances by the chunk.
                session.step += pred.action.shape[1] as u64;
                let rows = chunk_rows(&pred.action_pred, n_obs - 1);
                wire::f32_array(&[rows.len() / a, a], &rows)
            }
            Execution::Chunk => {
                session.step += pred.action.shape[1] as u64;
                wire::f32_array(&pred.action.shape[1..], &pred.action.data)
            }
            Execution::Ensemble { k } => {
                let start = n_obs - 1;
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
        Ok(Served {
            actions: value,
            timing,
            timestamp: options.timestamp,
        })
    }
}

/// The actions of a batch-1 chunk `[1, horizon, action_dim]` from row `from` on, flat.
fn chunk_rows(chunk: &HostTensor, from: usize) -> Vec<f32> {
    let a = chunk.shape[2];
    chunk.data[from * a..].to_vec()
}

/// `1 to N` for a contiguous range from 1, else the list.
fn describe_steps(steps: &[usize]) -> String {
    match steps.last() {
        Some(&last) if steps.len() == last && steps[0] == 1 => format!("1 to {last}"),
        _ => format!("{steps:?}"),
    }
}

/// Refuses a `num_steps` the policy's objective cannot sample with or beyond the server's bound.
fn check_steps(options: &RequestOptions, schema: &Schema) -> Result<(), RequestError> {
    match options.num_steps {
        Some(n) if !schema.allowed_steps.contains(&n) => {
            Err(RequestError::Option(WireError::BadArray {
                key: "num_steps".into(),
                reason: format!(
                    "{n} is not a step count this server samples with (metadata \
                     `allowed_num_steps`: {})",
                    describe_steps(&schema.allowed_steps)
                ),
            }))
        }
        _ => Ok(()),
    }
}

/// How long [`close`] waits for the client's answering close frame.
const CLOSE_WAIT: Duration = Duration::from_secs(1);

/// Sends a close frame with `code`, then reads (and drops) what the client still sends until
/// its answering close frame, for at most [`CLOSE_WAIT`], or until it sends nothing for one
/// [`POLL`]: closing the socket with a request of the client unread would reset the connection,
/// and the client could lose the close frame. Errors are ignored: the peer may be gone.
fn close(ws: &mut tungstenite::WebSocket<Connection>, code: CloseCode, reason: &str) {
    let _ = ws.close(Some(CloseFrame {
        code,
        reason: reason.to_string().into(),
    }));
    let _ = ws.flush();
    let deadline = Instant::now() + CLOSE_WAIT;
    while Instant::now() < deadline {
        if ws.read().is_err() {
            // Closed, gone, or silent for a poll interval.
            return;
        }
    }
}

/// A client's socket, with an overall deadline on the WebSocket handshake: until the handshake
/// is done, every read waits at most until the deadline (or the server's stop) and fails after
/// it, so a client that sends its handshake a byte at a time cannot hold a connection past
/// `handshake_timeout`, nor the server's stop.
struct Connection {
    tcp: TcpStream,
    /// Set during the handshake, `None` after it.
    handshake_deadline: Option<Instant>,
    /// The server's stop flag.
    stop: Arc<AtomicBool>,
}

impl Read for Connection {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let Some(deadline) = self.handshake_deadline else {
            return self.tcp.read(buf);
        };
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || self.stop.load(Ordering::Relaxed) {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "the WebSocket handshake took longer than the handshake timeout",
                ));
            }
            self.tcp.set_read_timeout(Some(left.min(POLL)))?;
            match self.tcp.read(buf) {
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                r => return r,
            }
        }
    }
}

impl Write for Connection {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.tcp.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.tcp.flush()
    }
}

/// Connections the process's open-file limit leaves room for (`RLIMIT_NOFILE` minus a
/// reserve); unbounded where the limit cannot be read.
fn descriptor_budget() -> usize {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit writes into the struct we pass and reads nothing else.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } == 0 {
            let soft = usize::try_from(lim.rlim_cur).unwrap_or(usize::MAX);
            return soft.saturating_sub(RESERVED_FDS).max(1);
        }
    }
    usize::MAX
}

/// A depth camera as metadata: its `features.<name>.camera` table.
fn camera_value(c: &maniflow::data::depth_camera::DepthCamera) -> Value {
    let f = |v: f64| Value::F64(v);
    let mut fields = vec![
        ("width", Value::from(c.width as i64)),
        ("height", Value::from(c.height as i64)),
        ("fx", f(c.fx)),
        ("fy", f(c.fy)),
        ("cx", f(c.cx)),
        ("cy", f(c.cy)),
        ("depth_unit", Value::from(c.depth_unit.as_str())),
    ];
    if let Some(m) = &c.extrinsic {
        fields.push((
            "extrinsic",
            Value::Array(
                m.iter()
                    .map(|row| Value::Array(row.iter().map(|&v| f(v)).collect()))
                    .collect(),
            ),
        ));
    }
    if let Some(d) = c.max_depth {
        fields.push(("max_depth", f(d)));
    }
    if let Some(n) = c.points {
        fields.push(("points", Value::from(n as i64)));
    }
    Value::Map(
        fields
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}
