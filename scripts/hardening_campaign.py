"""Issue 32's defects, reproduced against a `maniflow` binary, one line per check: what happened
(exit code, first line of the message, timings). Run it against an older build to see each
defect, against the current one to see it fixed (docs/notes/reliability.md, "Hardening, second
pass").

    .venv-metaworld/bin/python scripts/hardening_campaign.py BIN WORKDIR [CHECKS]

CHECKS: a comma-separated subset of text, accept, perclient, sigterm, prune, kills, metrics,
zero, python, inspect, predict (default: all). WORKDIR is emptied first. Needs numpy, msgpack
and websockets (the MetaWorld environment of scripts/setup_python.sh has them)."""
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "python"))
import numpy as np  # noqa: E402

BIN, WORK = os.path.abspath(sys.argv[1]), sys.argv[2]
ONLY = sys.argv[3].split(",") if len(sys.argv) > 3 else None
shutil.rmtree(WORK, ignore_errors=True)
os.makedirs(WORK)


def run(*args, env=None, timeout=300):
    p = subprocess.run([BIN, *args], capture_output=True, text=True, env=env, timeout=timeout)
    text = (p.stderr.strip() or p.stdout.strip()).splitlines()
    return p.returncode, (text[0] if text else ""), p.stdout


def say(name, *what):
    print(f"{name}: " + " | ".join(str(w) for w in what), flush=True)


# ---------- safetensors by hand
def st_read(path):
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8:8 + n])
    meta = header.pop("__metadata__", None)
    data = b[8 + n:]
    out = {}
    for k, v in header.items():
        s, e = v["data_offsets"]
        assert v["dtype"] == "F32", v["dtype"]
        out[k] = np.frombuffer(data[s:e], dtype=np.float32).reshape(v["shape"]).copy()
    return out, meta


def st_write(path, tensors):
    header, blobs, off = {}, [], 0
    for k, t in tensors.items():
        raw = np.ascontiguousarray(t, dtype=np.float32).tobytes()
        header[k] = {"dtype": "F32", "shape": list(t.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def bert_copy(name, edit_config=None, edit_weights=None):
    src = f"{ROOT}/crates/maniflow-text/tests/fixtures/bert"
    d = f"{WORK}/{name}"
    os.makedirs(d)
    cfg = json.load(open(f"{src}/config.json"))
    if edit_config:
        edit_config(cfg)
    json.dump(cfg, open(f"{d}/config.json", "w"))
    shutil.copy(f"{src}/tokenizer.json", f"{d}/tokenizer.json")
    t, _ = st_read(f"{src}/model.safetensors")
    if edit_weights:
        edit_weights(t)
    st_write(f"{d}/model.safetensors", t)
    return d


def wanted(name):
    return ONLY is None or name in ONLY


# ---------- 1, 2: text encoders
if wanted("text"):
    def pos1_cfg(c):
        c["max_position_embeddings"] = 1

    def pos1_w(t):
        t["embeddings.position_embeddings.weight"] = t["embeddings.position_embeddings.weight"][:1]

    d = bert_copy("pos1", pos1_cfg, pos1_w)
    rc, msg, _ = run("text-encode", "--encoder", d, "--text", "push", "--out", f"{WORK}/e.st")
    say("1 max_position_embeddings=1", f"exit {rc}", msg[:200])

    def nan_w(t):
        t["encoder.layer.1.output.dense.weight"].flat[5] = np.nan

    d = bert_copy("nan", None, nan_w)
    out = f"{WORK}/nan.st"
    rc, msg, _ = run("text-encode", "--encoder", d, "--text", "push", "--out", out)
    nan_out = os.path.exists(out) and bool(np.isnan(st_read(out)[0]["tokens"]).any())
    say("2 NaN encoder weight", f"exit {rc}", f"NaN embedding written: {nan_out}", msg[:200])

    d = bert_copy("devzero")
    os.remove(f"{d}/tokenizer.json")
    os.symlink("/dev/zero", f"{d}/tokenizer.json")
    rc, msg, _ = run("text-encode", "--encoder", d, "--text", "push", "--out", f"{WORK}/z.st")
    say("8 tokenizer.json -> /dev/zero", f"exit {rc}", msg[:200])

# ---------- server
CKPT = f"{WORK}/ckpt"
fx = f"{ROOT}/crates/maniflow/tests/fixtures/parity/xyz"
if any(wanted(n) for n in ["accept", "perclient", "sigterm"]):
    rc, msg, _ = run("convert-reference", "--state-dict", f"{fx}/state_dict.safetensors",
                     "--config", f"{fx}/config.toml", "--out", CKPT)
    assert rc == 0, msg


def serve(*extra, ulimit=None):
    cmd = [BIN, "serve", "--checkpoint", CKPT, "--port", "0", *extra]
    if ulimit:
        cmd = ["sh", "-c", f'ulimit -n {ulimit} && exec "$@"', "sh", *cmd]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    port = int(line.split("ws://127.0.0.1:")[1].split("/")[0])
    return p, port


UPGRADE = (b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")


def upgrade(port, source="127.0.0.1"):
    s = socket.socket()
    s.bind((source, 0))
    s.settimeout(10)
    s.connect(("127.0.0.1", port))
    s.sendall(UPGRADE)
    head = b""
    while b"\r\n\r\n" not in head:
        c = s.recv(1)
        if not c:
            break
        head += c
    return s, head.split(b"\r\n")[0].decode(errors="replace")


def health(port, timeout=3.0):
    t0 = time.perf_counter()
    try:
        s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        s.settimeout(timeout)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        a = s.recv(100)
        s.close()
        ok = a.startswith(b"HTTP/1.1 200")
    except OSError:
        ok = False
    return ok, time.perf_counter() - t0


def stop(p):
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(40)
    except subprocess.TimeoutExpired:
        p.kill()


if wanted("accept"):
    for n_silent, ulimit in [(300, None), (80, 64)]:
        extra = ["--max-connections", "4"] if ulimit is None else []
        p, port = serve(*extra, ulimit=ulimit)
        cap = 4 if ulimit is None else 64 - 16
        held = [upgrade(port)[0] for _ in range(cap)]
        silent = []
        for _ in range(n_silent):
            try:
                silent.append(socket.create_connection(("127.0.0.1", port), timeout=2))
            except OSError:
                pass
        probes = [health(port) for _ in range(5)]
        answered = sum(ok for ok, _ in probes)
        worst = max(t for _, t in probes)
        say(f"3 {n_silent} silent sockets at the cap" + (f" (ulimit -n {ulimit})" if ulimit else ""),
            f"/healthz answered {answered}/5 (3 s timeout each), slowest {worst:.2f} s")
        for x in held + silent:
            x.close()
        stop(p)

if wanted("perclient"):
    p, port = serve()
    mine = []
    statuses = {}
    for _ in range(256):
        s, st = upgrade(port)
        statuses[st] = statuses.get(st, 0) + 1
        mine.append(s)
    other, st2 = upgrade(port, "127.0.0.2")
    say("4 256 silent WebSockets from one address", statuses, f"then 127.0.0.2: {st2}")
    for x in mine:
        x.close()
    other.close()
    stop(p)

if wanted("sigterm"):
    from maniflow_envs.client import PolicyClient

    p, port = serve()
    state = {"stopped": False, "after": 0, "closes": [], "served": 0}
    lock = threading.Lock()

    def client(k):
        rng = np.random.default_rng(k)
        try:
            c = PolicyClient("127.0.0.1", port)
        except Exception as e:  # noqa: BLE001
            with lock:
                state["closes"].append(f"connect: {e}")
            return
        try:
            while True:
                late = state["stopped"]
                obs = {"point_cloud": rng.standard_normal((64, 3)).astype(np.float32),
                       "agent_pos": rng.standard_normal(9).astype(np.float32)}
                c.infer(obs)
                with lock:
                    state["served"] += 1
                    if late:
                        state["after"] += 1
        except Exception as e:  # noqa: BLE001 - the connection's end is what is measured
            with lock:
                state["closes"].append(getattr(c._ws, "close_code", None) or repr(e))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(20)]
    for t in threads:
        t.start()
    time.sleep(3)
    t0 = time.perf_counter()
    state["stopped"] = True
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(60)
    except subprocess.TimeoutExpired:
        p.kill()
    took = time.perf_counter() - t0
    for t in threads:
        t.join(10)
    codes = {}
    for c in state["closes"]:
        codes[str(c)] = codes.get(str(c), 0) + 1
    say("5 SIGTERM with 20 clients streaming", f"exit {p.returncode} after {took:.2f} s",
        f"{state['after']} replies after the signal ({state['served']} in all)",
        f"client close codes {codes}")

# ---------- training
DATA = f"{WORK}/demo.zarr"
if any(wanted(n) for n in ["prune", "kills", "metrics", "zero", "inspect", "predict"]):
    rc, msg, _ = run("data", "synth", "--out", DATA, "--episodes", "6")
    assert rc == 0, msg


def train(out, epochs, *extra):
    return run("train", "--config", "tiny", "--set", f"train.epochs={epochs}", "--set",
               "train.checkpoint_every=1", "--data", DATA, "--out", out, *extra)


if wanted("prune"):
    run_dir = f"{WORK}/run_prune"
    train(run_dir, 2)
    ck = f"{run_dir}/checkpoints"
    half = f"{ck}/step_0000000"
    os.makedirs(half)
    open(f"{half}/config.toml", "w").write("x")
    rc, msg, out = train(run_dir, 3, "--resume")
    left = sorted(os.listdir(ck))
    say("6 half-deleted step folder, then --resume", f"exit {rc}",
        f"left in checkpoints/: {left}")

if wanted("kills"):
    # kill -9 at random times while every epoch writes a checkpoint and prunes the previous one;
    # after each kill no step_N folder may be missing files.
    import random

    files = {"config.toml", "model.safetensors", "ema.safetensors", "optimizer.safetensors",
             "normalizer.json", "state.json"}
    run_dir = f"{WORK}/run_kills"
    cmd = [BIN, "train", "--config", "tiny", "--set", "train.epochs=400", "--set",
           "train.checkpoint_every=1", "--set", "train.keep_best=0", "--data", DATA, "--out", run_dir]
    rng = random.Random(32)
    half = []
    for i in range(40):
        p = subprocess.Popen(cmd + (["--resume"] if os.path.isdir(run_dir) else []),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.6, 2.5))
        p.send_signal(signal.SIGKILL)
        p.wait()
        ck = f"{run_dir}/checkpoints"
        for n in (os.listdir(ck) if os.path.isdir(ck) else []):
            if n.startswith("step_") and not files <= set(os.listdir(f"{ck}/{n}")):
                half.append((i, n))
    rc, msg, out = run(*cmd[1:], "--resume")
    say("6 40 kill -9 during training with pruning", f"half-deleted step folders seen: {half}",
        f"final resume exit {rc}", f"left: {sorted(os.listdir(f'{run_dir}/checkpoints'))}")

if wanted("metrics"):
    run_dir = f"{WORK}/run_metrics"
    train(run_dir, 2)
    m = f"{run_dir}/metrics.jsonl"
    text = open(m).read()
    open(m, "w").write(text + text.splitlines()[-1][:12])
    rc, msg, out = train(run_dir, 3, "--resume")
    say("8 torn last line of metrics.jsonl, then --resume", f"exit {rc}",
        (msg if rc else out.strip().splitlines()[-3])[:200])

if wanted("zero"):
    run_dir = f"{WORK}/run_zero"
    train(run_dir, 2)
    rc, msg, out = train(run_dir, 2, "--resume")
    line = [l for l in out.splitlines() if "trained" in l or "nothing" in l]
    say("8 resume with nothing left to train", f"exit {rc}", (line[0] if line else msg)[:200])

if wanted("python"):
    env = dict(os.environ, MANIFLOW_PYTHON="")
    rc, msg, _ = run("demos", "--env", "metaworld:reach", "--out", f"{WORK}/mw.zarr",
                     "--episodes", "1", env=env, timeout=120)
    say("8 empty MANIFLOW_PYTHON", f"exit {rc}", msg[:200])

if wanted("inspect"):
    d = f"{WORK}/inspect.zarr"
    shutil.copytree(DATA, d)
    os.makedirs(f"{d}/data/state3")
    open(f"{d}/data/state3/zarr.json", "w").write('{"zarr_format": 3}')
    os.symlink("loop", f"{d}/data/loop")
    pr = subprocess.run([BIN, "data", "inspect", d], capture_output=True, text=True)
    rc, out = pr.returncode, pr.stdout + pr.stderr
    flagged = [l[:90] for l in out.splitlines() if "state3" in l or "loop" in l]
    say("8 data inspect with a zarr v3 array and a link loop", f"exit {rc}",
        flagged or "nothing said about them")

if wanted("predict"):
    run_dir = f"{WORK}/run_predict"
    train(run_dir, 1)
    obs = f"{WORK}/obs.st"
    st_write(obs, {"point_cloud": np.zeros((1, 2, 48, 3), np.float32),
                   "agent_pos": np.zeros((1, 2, 3), np.float32)})
    rc, msg, _ = run("predict", "--checkpoint", run_dir, "--obs", obs, "--out",
                     f"{WORK}/nowhere/a.st")
    say("8 predict --out into a missing folder", f"exit {rc}", msg[:200])
