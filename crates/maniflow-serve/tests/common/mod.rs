//! What the server's integration tests share: the tiny policy behind a server on a free
//! loopback port, clients that connect and ask, HTTP probes.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use burn::tensor::Device;
use maniflow::data::Normalizer;
use maniflow::{Config, Policy, PolicyNet};
use maniflow_serve::wire::{self, NdArray};
use maniflow_serve::{Execution, PolicyServer, ServerConfig};
use rmpv::Value;
use tungstenite::Message;

pub fn start(execution: Execution) -> (u16, Arc<AtomicBool>, Arc<PolicyServer>) {
    start_with(execution, false)
}

/// The tiny config behind a server; with `perturbed`, every weight is set to a non-trivial
/// value so that actions depend on the observation history (a fresh network predicts exactly 0
/// whatever it sees).
pub fn start_with(
    execution: Execution,
    perturbed: bool,
) -> (u16, Arc<AtomicBool>, Arc<PolicyServer>) {
    serve(tiny_policy(perturbed), execution, 2)
}

/// `policy` behind a server on a free loopback port, answering with `steps` steps.
pub fn serve(
    policy: Policy,
    execution: Execution,
    steps: usize,
) -> (u16, Arc<AtomicBool>, Arc<PolicyServer>) {
    let cfg = ServerConfig {
        max_message_bytes: 1 << 16,
        n_points: 20,
        ..ServerConfig::new(steps, execution)
    };
    let (port, stop, server, _) = serve_with(policy, cfg);
    (port, stop, server)
}

/// `policy` behind a server with settings `cfg`; also the thread running `serve`.
pub fn serve_with(
    policy: Policy,
    cfg: ServerConfig,
) -> (
    u16,
    Arc<AtomicBool>,
    Arc<PolicyServer>,
    std::thread::JoinHandle<()>,
) {
    let server = Arc::new(PolicyServer::new(policy, Device::flex(), cfg));
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let stop = Arc::new(AtomicBool::new(false));
    let (s, st) = (server.clone(), stop.clone());
    let thread = std::thread::spawn(move || s.serve(listener, st));
    (port, stop, server, thread)
}

/// The tiny policy with identity normalisers; with `perturbed`, every weight set to a
/// non-trivial value.
pub fn tiny_policy(perturbed: bool) -> Policy {
    let device = Device::flex();
    let config = Config::load("tiny", &[]).unwrap();
    let normalizer = Normalizer::identity([("point_cloud", 3), ("agent_pos", 3), ("action", 2)]);
    let mut net = PolicyNet::new(&config, &device);
    if perturbed {
        net = perturb(net);
    }
    Policy::new(config, normalizer, net)
}

/// `net` with every weight set to a non-trivial value.
pub fn perturb(net: PolicyNet) -> PolicyNet {
    let mut tensors = maniflow::weights::collect(&net);
    for (k, t) in tensors.values_mut().enumerate() {
        for (i, x) in t.data.iter_mut().enumerate() {
            *x = (0.37 * i as f32 + k as f32).sin() * 0.3;
        }
    }
    maniflow::weights::load_into(net, &tensors, std::path::Path::new("perturbed")).unwrap()
}

/// One request of client `c` at step `i`: a cloud and a state that differ by client and step.
pub fn client_obs(c: usize, i: usize) -> Vec<u8> {
    let pc: Vec<f32> = (0..60)
        .map(|k| ((k * 7 + c * 13 + i * 3) % 11) as f32 * 0.05)
        .collect();
    let ap: Vec<f32> = (0..3).map(|k| 0.1 * (c + k + i) as f32).collect();
    wire::pack(&Value::Map(vec![
        ("point_cloud".into(), wire::f32_array(&[20, 3], &pc)),
        ("agent_pos".into(), wire::f32_array(&[3], &ap)),
    ]))
}

/// The replies of client `c` to its 4 requests, each as the f32 actions.
pub fn client_run(port: u16, c: usize) -> Vec<Vec<f32>> {
    let (mut ws, _) = connect(port);
    (0..4)
        .map(|i| {
            ws.send(Message::Binary(client_obs(c, i).into())).unwrap();
            let r = reply(&mut ws).unwrap();
            let a = NdArray::from_value(map_get(&r, "actions"), "actions").unwrap();
            a.to_f32("actions").unwrap()
        })
        .collect()
}

/// HTTP GET `path` on the server; the whole response.
pub fn http_get(port: u16, path: &str) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes())
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

pub type Ws = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

pub fn connect(port: u16) -> (Ws, Value) {
    let (mut ws, _) = tungstenite::connect(format!("ws://127.0.0.1:{port}/")).unwrap();
    let meta = match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("expected a binary metadata frame, got {other:?}"),
    };
    (ws, meta)
}

pub fn obs(points: usize, agent: usize) -> Vec<u8> {
    let pc: Vec<f32> = (0..points * 3).map(|i| (i % 7) as f32 * 0.1).collect();
    let ap: Vec<f32> = vec![0.2; agent];
    wire::pack(&Value::Map(vec![
        ("point_cloud".into(), wire::f32_array(&[points, 3], &pc)),
        ("agent_pos".into(), wire::f32_array(&[agent], &ap)),
        ("prompt".into(), "push".into()),
    ]))
}

pub fn map_get<'a>(v: &'a Value, key: &str) -> &'a Value {
    v.as_map()
        .unwrap()
        .iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("no `{key}` in {v}"))
}

pub fn reply(ws: &mut Ws) -> Result<Value, String> {
    match ws.read().unwrap() {
        Message::Binary(b) => Ok(rmpv::decode::read_value(&mut &b[..]).unwrap()),
        Message::Text(t) => Err(t.to_string()),
        other => panic!("unexpected {other:?}"),
    }
}
