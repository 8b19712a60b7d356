//! The server end to end over loopback: metadata frame, request/response with `server_timing`,
//! per-connection history, errors as a text frame + close 1011 without taking the server down,
//! oversized requests, `GET /healthz` and `/metrics`, several clients at once in shared batches,
//! the connection cap, the idle timeout and the graceful stop.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use burn::tensor::Device;
use maniflow::data::Normalizer;
use maniflow::{Config, Policy, PolicyNet};
use maniflow_serve::wire::{self, NdArray};
use maniflow_serve::{Execution, ServerConfig};
use rmpv::Value;
use tungstenite::Message;

mod common;
use common::*;

/// Issue 10: concurrent clients are served in shared batches, and each gets the actions it
/// would get alone (its own history and noise).
#[test]
fn concurrent_clients_are_batched_and_get_their_own_actions() {
    let cfg = ServerConfig {
        n_points: 20,
        batch: maniflow_serve::BatchConfig {
            // Long enough that the 6 clients' requests always meet in one batch.
            window: std::time::Duration::from_millis(300),
            ..Default::default()
        },
        ..ServerConfig::new(2, Execution::Chunk)
    };
    let (port, stop, server, _) = serve_with(tiny_policy(true), cfg.clone());
    let handles: Vec<_> = (0..6)
        .map(|c| std::thread::spawn(move || client_run(port, c)))
        .collect();
    let together: Vec<Vec<Vec<f32>>> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let metrics = http_get(port, "/metrics");
    stop.store(true, Ordering::Relaxed);
    assert_eq!(server.stats.served.load(Ordering::Relaxed), 24);
    let batches: usize = metrics
        .lines()
        .find_map(|l| l.strip_prefix("maniflow_batch_size_count "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(batches < 24, "24 requests in {batches} passes:\n{metrics}");
    // Each client alone, on a fresh server.
    let (port, stop, _, _) = serve_with(tiny_policy(true), cfg);
    for (c, got) in together.iter().enumerate() {
        let alone = client_run(port, c);
        for (a, b) in got.iter().flatten().zip(alone.iter().flatten()) {
            assert!((a - b).abs() < 1e-4, "client {c}: {a} batched vs {b} alone");
        }
        assert_ne!(got, &together[(c + 1) % 6], "clients see different actions");
    }
    stop.store(true, Ordering::Relaxed);
}

/// Issue 10: a connection beyond the cap gets HTTP 503 while health and metrics still answer;
/// a silent connection is closed after the idle timeout; on stop, `serve` returns after its
/// connections have closed.
#[test]
fn connection_cap_idle_timeout_and_graceful_stop() {
    let cfg = ServerConfig {
        n_points: 20,
        max_connections: 2,
        first_request_timeout: std::time::Duration::from_millis(1500),
        idle_timeout: std::time::Duration::from_millis(1500),
        ..ServerConfig::new(1, Execution::Chunk)
    };
    let (port, stop, server, thread) = serve_with(tiny_policy(true), cfg);
    let (mut a, _) = connect(port);
    let (_b, _) = connect(port);
    match tungstenite::connect(format!("ws://127.0.0.1:{port}/")) {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 503),
        other => panic!("a third connection must be refused with 503, got {other:?}"),
    }
    assert!(http_get(port, "/healthz").starts_with("HTTP/1.1 200"));
    let metrics = http_get(port, "/metrics");
    assert!(metrics.contains("maniflow_busy_total 1\n"), "{metrics}");
    assert!(
        metrics.contains("maniflow_connections_open 2\n"),
        "{metrics}"
    );
    // `a` keeps working; `b` stays silent and is closed (code 1001) after 1.5 s (long enough for the checks above on a loaded machine).
    a.send(Message::Binary(client_obs(0, 0).into())).unwrap();
    assert!(reply(&mut a).is_ok());
    std::thread::sleep(std::time::Duration::from_millis(2500));
    assert!(server.stats.idle_closed.load(Ordering::Relaxed) >= 1);
    // Stop: serve returns once the connections are gone.
    let (mut c, _) = connect(port);
    c.send(Message::Binary(client_obs(1, 0).into())).unwrap();
    // Give the connection's thread time to read the request (a request still in the socket
    // when the stop is seen is not in flight; on a loaded machine the thread may not have run).
    std::thread::sleep(std::time::Duration::from_millis(300));
    stop.store(true, Ordering::Relaxed);
    assert!(reply(&mut c).is_ok(), "the request in flight is answered");
    let started = std::time::Instant::now();
    thread.join().unwrap();
    assert!(started.elapsed() < std::time::Duration::from_secs(5));
    match c.read() {
        Ok(Message::Close(Some(f))) => assert_eq!(u16::from(f.code), 1001),
        other => panic!("expected a close frame 1001, got {other:?}"),
    }
}

/// Issue 10: the handshake timeout bounds the whole handshake. A silent socket and a client
/// that sends its upgrade request a few bytes at a time (each read well within the timeout) are
/// both dropped once `handshake_timeout` has passed, and a proper client still connects.
#[test]
fn slow_or_silent_handshakes_are_dropped_at_the_handshake_timeout() {
    use std::time::{Duration, Instant};
    let cfg = ServerConfig {
        n_points: 20,
        handshake_timeout: Duration::from_millis(500),
        ..ServerConfig::new(1, Execution::Chunk)
    };
    let (port, stop, server, thread) = serve_with(tiny_policy(false), cfg);
    let active = || server.stats.active.load(Ordering::SeqCst);
    let _silent = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut slow = TcpStream::connect(("127.0.0.1", port)).unwrap();
    slow.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n")
        .unwrap();
    let started = Instant::now();
    let wait_until = |limit: Duration, what: &str, done: &dyn Fn() -> bool| {
        while !done() {
            assert!(started.elapsed() < limit, "{what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    wait_until(Duration::from_secs(2), "both connections accepted", &|| {
        active() == 2
    });
    // One header line every 100 ms: no single read waits anywhere near the timeout.
    let mut dropped_after = None;
    for i in 0..40 {
        std::thread::sleep(Duration::from_millis(100));
        let _ = slow.write_all(format!("X-Pad-{i}: a\r\n").as_bytes());
        if active() == 0 {
            dropped_after = Some(started.elapsed());
            break;
        }
    }
    let after = dropped_after.expect("a slow handshake held its connection past 4 s");
    assert!(
        after < Duration::from_millis(1500),
        "dropped only after {after:?}"
    );
    // The slow client sees the connection closed.
    slow.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut buf = [0u8; 64];
    assert!(matches!(slow.read(&mut buf), Ok(0) | Err(_)));
    let (mut ws, _) = connect(port);
    ws.send(Message::Binary(client_obs(0, 0).into())).unwrap();
    assert!(reply(&mut ws).is_ok());
    drop(ws);
    stop.store(true, Ordering::Relaxed);
    thread.join().unwrap();
}

#[test]
fn request_response_errors_and_health() {
    let (port, stop, server) = start(Execution::Chunk);
    let (mut ws, meta) = connect(port);
    assert_eq!(map_get(&meta, "policy").as_str(), Some("maniflow"));
    assert_eq!(map_get(&meta, "action_dim").as_i64(), Some(2));
    assert_eq!(map_get(&meta, "horizon").as_i64(), Some(4));
    let shape = map_get(map_get(&meta, "observation"), "point_cloud");
    assert_eq!(
        shape
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect::<Vec<_>>(),
        vec![20, 3]
    );

    // Two valid requests: actions [n_action_steps, action_dim], timing on both, prev_total on the second.
    ws.send(Message::Binary(obs(20, 3).into())).unwrap();
    let r1 = reply(&mut ws).unwrap();
    let actions = NdArray::from_value(map_get(&r1, "actions"), "actions").unwrap();
    assert_eq!(
        (actions.dtype.as_str(), actions.shape.clone()),
        ("<f4", vec![3, 2])
    );
    assert!(
        map_get(map_get(&r1, "server_timing"), "infer_ms")
            .as_f64()
            .unwrap()
            > 0.0
    );
    ws.send(Message::Binary(obs(20, 3).into())).unwrap();
    let r2 = reply(&mut ws).unwrap();
    assert!(map_get(map_get(&r2, "server_timing"), "prev_total_ms")
        .as_f64()
        .is_some());

    // A second client at the same time is served independently.
    let (mut other, _) = connect(port);
    other.send(Message::Binary(obs(20, 3).into())).unwrap();
    assert!(reply(&mut other).is_ok());

    // Malformed requests: text frame naming the problem, then close; the server keeps serving.
    for (bad, needle) in [
        (obs(20, 5), "agent_pos"),
        (
            wire::pack(&Value::Map(vec![(
                "point_cloud".into(),
                wire::f32_array(&[20, 3], &[0.0; 60]),
            )])),
            "missing key `agent_pos`",
        ),
        (b"\x82\xa1 definitely not msgpack".to_vec(), "msgpack"),
        (vec![0x92, 0x01, 0x02], "map"),
        (obs(20_000, 3), "too large"),
    ] {
        let (mut ws, _) = connect(port);
        ws.send(Message::Binary(bad.into())).unwrap();
        let err = reply(&mut ws).unwrap_err();
        assert!(err.contains(needle), "{needle}: {err}");
        match ws.read() {
            Ok(Message::Close(Some(frame))) => assert_eq!(u16::from(frame.code), 1011),
            other => panic!("expected close 1011, got {other:?}"),
        }
    }
    // Changing the number of points within one connection is refused too.
    ws.send(Message::Binary(obs(21, 3).into())).unwrap();
    assert!(reply(&mut ws).unwrap_err().contains("earlier steps"));
    other.send(Message::Binary(obs(20, 3).into())).unwrap();
    assert!(reply(&mut other).is_ok(), "other clients are unaffected");

    // Health check on the same port.
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    assert!(
        text.starts_with("HTTP/1.1 200") && text.ends_with("OK\n"),
        "{text}"
    );

    // The same request split over two TCP segments (issue 10, class 8).
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_nodelay(true).unwrap();
    s.write_all(b"GET /hea").unwrap();
    s.flush().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(100));
    s.write_all(b"lthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");

    assert_eq!(server.stats.served.load(Ordering::Relaxed), 4);
    assert_eq!(server.stats.refused.load(Ordering::Relaxed), 6);
    stop.store(true, Ordering::Relaxed);
}

#[test]
fn ensembling_replies_one_action_per_request() {
    let (port, stop, _) = start(Execution::Ensemble { k: 0.01 });
    let (mut ws, meta) = connect(port);
    assert_eq!(map_get(&meta, "execution").as_str(), Some("ensemble"));
    for _ in 0..4 {
        ws.send(Message::Binary(obs(20, 3).into())).unwrap();
        let r = reply(&mut ws).unwrap();
        let a = NdArray::from_value(map_get(&r, "actions"), "actions").unwrap();
        assert_eq!(a.shape, vec![1, 2]);
    }
    stop.store(true, Ordering::Relaxed);
}

/// `frames` observations stacked as one request (`[frames, 20, 3]`, `[frames, 3]`), or one frame
/// (`[20, 3]`, `[3]`) when `stacked` is false; frame `f` is filled with `0.1 * (f + 1)`-ish values.
fn history_request(frames: &[usize], stacked: bool) -> Vec<u8> {
    let frame_pc = |f: usize| -> Vec<f32> {
        (0..60)
            .map(|i| ((i * (f + 3)) % 11) as f32 * 0.1 - 0.5)
            .collect()
    };
    let frame_ap = |f: usize| -> Vec<f32> { vec![0.3 * f as f32 - 0.4, 0.1, -0.2] };
    let pc: Vec<f32> = frames.iter().flat_map(|&f| frame_pc(f)).collect();
    let ap: Vec<f32> = frames.iter().flat_map(|&f| frame_ap(f)).collect();
    let (pc_shape, ap_shape) = if stacked {
        (vec![frames.len(), 20, 3], vec![frames.len(), 3])
    } else {
        (vec![20, 3], vec![3])
    };
    wire::pack(&Value::Map(vec![
        ("point_cloud".into(), wire::f32_array(&pc_shape, &pc)),
        ("agent_pos".into(), wire::f32_array(&ap_shape, &ap)),
    ]))
}

fn actions_of(ws: &mut Ws, request: Vec<u8>) -> Vec<f32> {
    ws.send(Message::Binary(request.into())).unwrap();
    let r = reply(ws).unwrap();
    NdArray::from_value(map_get(&r, "actions"), "actions")
        .unwrap()
        .to_f32("actions")
        .unwrap()
}

#[test]
fn whole_history_requests_replace_the_server_side_history() {
    let (port, stop, _) = start_with(Execution::Chunk, true);
    let (_, meta) = connect(port);
    assert_eq!(map_get(&meta, "accepts_history").as_bool(), Some(true));
    assert_eq!(map_get(&meta, "n_obs_steps").as_i64(), Some(2));

    // One frame per request: the server pairs frame 2 with the frame of the previous request.
    let (mut a, _) = connect(port);
    let _ = actions_of(&mut a, history_request(&[1], false));
    let one_by_one = actions_of(&mut a, history_request(&[2], false));
    // The whole history in each request gives the same input (and the same noise seed).
    let (mut b, _) = connect(port);
    let _ = actions_of(&mut b, history_request(&[1, 1], true));
    let stacked = actions_of(&mut b, history_request(&[1, 2], true));
    assert_eq!(one_by_one, stacked);
    // A history the client built from other frames is used as sent, not merged with the old one.
    let (mut c, _) = connect(port);
    let _ = actions_of(&mut c, history_request(&[1, 1], true));
    let other = actions_of(&mut c, history_request(&[0, 2], true));
    assert_ne!(other, stacked, "the sent history decides the action");

    // A history of the wrong length is refused with both accepted forms named.
    let (mut d, _) = connect(port);
    d.send(Message::Binary(history_request(&[0, 1, 2], true).into()))
        .unwrap();
    let err = reply(&mut d).unwrap_err();
    assert!(
        err.contains("[2, points, 3]") && err.contains("one frame"),
        "{err}"
    );
    stop.store(true, Ordering::Relaxed);
}

/// Issue 7: an image policy is served like any other. The metadata lists its image feature with
/// its frame shape, a request with a uint8 camera image (as numpy clients send them) gets
/// actions, and an image of the wrong size is an error naming the feature.
#[test]
fn image_policies_are_served_and_validated() {
    let device = Device::flex();
    let text = "name = \"image\"\n[policy]\nhorizon = 4\nn_obs_steps = 2\nn_action_steps = 3\n\
                action_dim = 2\n[features.image]\nkind = \"rgb\"\nshape = [16, 16, 3]\n\
                [features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\n\
                [model]\nn_layer = 1\nn_head = 2\nn_emb = 32\ntime_embed_dim = 16\n";
    let config = Config::from_toml_str(text, "image.toml", &[]).unwrap();
    let normalizer = Normalizer::identity([("agent_pos", 3), ("action", 2)]);
    let net = PolicyNet::new(&config, &device);
    let policy = Policy::new(config, normalizer, net);
    let (port, stop, _server) = serve(policy, Execution::Chunk, 1);

    let (mut ws, meta) = connect(port);
    let obs_meta = map_get(&meta, "observation");
    let dims = |v: &Value| -> Vec<i64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_i64().unwrap())
            .collect()
    };
    assert_eq!(dims(map_get(obs_meta, "image")), vec![16, 16, 3]);
    assert_eq!(dims(map_get(obs_meta, "agent_pos")), vec![3]);
    let u8_image = |side: usize| {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary((0..side * side * 3).map(|i| (i % 251) as u8).collect()),
            ),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(vec![
                    (side as u64).into(),
                    (side as u64).into(),
                    3u64.into(),
                ]),
            ),
        ])
    };
    let request = |side: usize| {
        wire::pack(&Value::Map(vec![
            ("image".into(), u8_image(side)),
            ("agent_pos".into(), wire::f32_array(&[3], &[0.1, 0.2, 0.3])),
        ]))
    };
    ws.send(Message::Binary(request(16).into())).unwrap();
    let r = reply(&mut ws).unwrap();
    let actions = NdArray::from_value(map_get(&r, "actions"), "actions").unwrap();
    assert_eq!(actions.shape, vec![3, 2]);
    ws.send(Message::Binary(request(12).into())).unwrap();
    let e = reply(&mut ws).unwrap_err();
    assert!(e.contains("image") && e.contains("[16, 16, 3]"), "{e}");
    stop.store(true, Ordering::Relaxed);
}

/// Issue 8: a language policy reads the openpi `prompt` as its instruction. The metadata says
/// it needs one; different prompts give different actions for the same observation; a
/// connection that never sent one gets an error naming `prompt`, and a later request without
/// one acts on the connection's latest prompt.
#[test]
fn language_policies_read_the_prompt() {
    let device = Device::flex();
    let text = "name = \"lang\"\n[policy]\nhorizon = 4\nn_obs_steps = 2\nn_action_steps = 3\n\
                action_dim = 2\n[features.point_cloud]\nkind = \"point_cloud\"\nshape = [0, 3]\n\
                [features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\n\
                [features.instruction]\nkind = \"language\"\nshape = [4, 8]\nencoder = \"words\"\n\
                [encoder]\ncontext_points = 8\noutput_dim = 16\nstate_mlp = [8]\n\
                [model]\nn_layer = 1\nn_head = 2\nn_emb = 32\ntime_embed_dim = 16\n";
    let config = Config::from_toml_str(text, "lang.toml", &[]).unwrap();
    let normalizer = Normalizer::identity([("point_cloud", 3), ("agent_pos", 3), ("action", 2)]);
    let net = perturb(PolicyNet::new(&config, &device));
    let encoder = maniflow::features::text::testing::WordHashEncoder {
        width: 8,
        max_tokens: 8,
    };
    let policy = Policy::new(config, normalizer, net)
        .with_text_encoder(Arc::new(encoder))
        .unwrap();
    let (port, stop, _server) = serve(policy, Execution::Chunk, 1);
    let request = |prompt: Option<Value>| {
        let pc: Vec<f32> = (0..60).map(|i| (i % 7) as f32 * 0.1).collect();
        let mut fields = vec![
            (
                "point_cloud".into(),
                wire::f32_array(&[2, 20, 3], &[&pc[..], &pc[..]].concat()),
            ),
            ("agent_pos".into(), wire::f32_array(&[2, 3], &[0.2; 6])),
        ];
        fields.extend(prompt.map(|p| ("prompt".into(), p)));
        wire::pack(&Value::Map(fields))
    };
    let (mut ws, meta) = connect(port);
    assert_eq!(map_get(&meta, "requires_prompt").as_bool(), Some(true));
    let observation = map_get(&meta, "observation").as_map().unwrap();
    assert!(
        observation
            .iter()
            .all(|(k, _)| k.as_str() != Some("instruction")),
        "the instruction is the prompt, not an observation array: {meta}"
    );
    let e = actions_or_error(&mut ws, request(None)).unwrap_err();
    assert!(e.contains("prompt") && e.contains("instruction"), "{e}");

    // Each connection's first request draws the same noise: only the prompt differs.
    let first = |prompt: &str| {
        let (mut ws, _) = connect(port);
        let a = actions_or_error(&mut ws, request(Some(prompt.into()))).unwrap();
        (ws, a)
    };
    let (_, left) = first("go left");
    let (mut ws, right) = first("go right");
    assert_ne!(left, right, "the prompt must change the actions");
    assert_eq!(first("go right").1, right);
    // A second request without a prompt acts on the connection's latest one: as if it had sent
    // it again (same step, so the same noise), not as another prompt would.
    let again = actions_or_error(&mut ws, request(None)).unwrap();
    let second = |prompt: &str| {
        let (mut ws, _) = first("go right");
        actions_or_error(&mut ws, request(Some(prompt.into()))).unwrap()
    };
    assert_eq!(again, second("go right"));
    assert_ne!(again, second("go left"));
    let e = actions_or_error(&mut ws, request(Some(Value::from(3)))).unwrap_err();
    assert!(e.contains("prompt") && e.contains("string"), "{e}");
    stop.store(true, Ordering::Relaxed);
}

/// The reply's actions, or the server's error text.
fn actions_or_error(ws: &mut Ws, request: Vec<u8>) -> Result<Vec<f32>, String> {
    ws.send(Message::Binary(request.into())).unwrap();
    let r = reply(ws)?;
    let a = NdArray::from_value(map_get(&r, "actions"), "actions").unwrap();
    Ok(a.to_f32("actions").unwrap())
}

/// `client_obs(c, i)` with extra top-level fields.
fn obs_with(c: usize, i: usize, extra: Vec<(&str, Value)>) -> Vec<u8> {
    let mut v = rmpv::decode::read_value(&mut &client_obs(c, i)[..]).unwrap();
    if let Value::Map(m) = &mut v {
        m.extend(extra.into_iter().map(|(k, v)| (Value::from(k), v)));
    }
    wire::pack(&v)
}

/// Issue 28: a request may choose its step count and seed and send a timestamp, which the
/// reply echoes beside the queue wait and inference time; the metadata says what is allowed.
/// A wrong setting (a step count outside the allowed ones, a committed prefix without its
/// delay) is answered with an error naming the field, and the connection keeps serving.
#[test]
fn requests_choose_steps_and_seed_and_get_their_timestamp_back() {
    let (port, stop, _server) = start_with(Execution::Chunk, true);
    let (mut ws, meta) = connect(port);
    let allowed = map_get(&meta, "allowed_num_steps").as_array().unwrap();
    assert_eq!(
        allowed.len(),
        100,
        "the maniflow objective samples with 1 to 100 steps here"
    );
    // Not trained with train.realtime; DiT-X on Burn's ops (this test's policy keeps it) can
    // be guided.
    assert_eq!(
        map_get(&meta, "realtime_modes").as_array().unwrap(),
        &vec![Value::from("rtc-guided")]
    );
    assert!(map_get(&meta, "max_delay").is_nil());
    let actions = |ws: &mut Ws, extra: Vec<(&str, Value)>| -> (Vec<f32>, Value) {
        ws.send(Message::Binary(obs_with(0, 0, extra).into()))
            .unwrap();
        let r = reply(ws).unwrap();
        let a = NdArray::from_value(map_get(&r, "actions"), "actions").unwrap();
        (a.to_f32("actions").unwrap(), r)
    };
    let (a, r) = actions(
        &mut ws,
        vec![("seed", Value::from(5)), ("timestamp", Value::F64(123.5))],
    );
    assert_eq!(map_get(&r, "timestamp").as_f64(), Some(123.5));
    let timing = map_get(&r, "server_timing");
    for key in ["infer_ms", "queue_ms"] {
        assert!(map_get(timing, key).as_f64().unwrap() >= 0.0, "{key}");
    }
    // The same seed on another connection gives the same actions; another seed or step count
    // other ones.
    let (mut other, _) = connect(port);
    assert_eq!(actions(&mut other, vec![("seed", Value::from(5))]).0, a);
    assert_ne!(actions(&mut other, vec![("seed", Value::from(6))]).0, a);
    let (ten, _) = actions(
        &mut other,
        vec![("seed", Value::from(5)), ("num_steps", Value::from(10))],
    );
    assert_ne!(ten, a);
    for (key, v, expect) in [
        ("num_steps", Value::from(0), "1 to 100"),
        ("num_steps", Value::from(101), "1 to 100"),
        ("seed", Value::from(-3), "negative"),
        ("delay", Value::from(2), "send them as prev_actions"),
    ] {
        ws.send(Message::Binary(obs_with(0, 1, vec![(key, v)]).into()))
            .unwrap();
        let e = reply(&mut ws).unwrap_err();
        assert!(e.contains(&format!("`{key}`")) && e.contains(expect), "{e}");
    }
    // The connection still serves.
    assert_eq!(
        actions(&mut ws, vec![("seed", Value::from(5))]).0.len(),
        a.len()
    );
    // The whole chunk from the observation on (horizon 4, 2 observations: 3 actions), whose
    // executed part is the ordinary reply.
    assert_eq!(map_get(&meta, "chunk_length").as_i64(), Some(3));
    let (full, _) = actions(
        &mut other,
        vec![
            ("seed", Value::from(5)),
            ("full_chunk", Value::Boolean(true)),
        ],
    );
    assert_eq!(full.len(), 3 * 2);
    assert_eq!(&full[..a.len()], &a[..]);
    stop.store(true, Ordering::Relaxed);
}
