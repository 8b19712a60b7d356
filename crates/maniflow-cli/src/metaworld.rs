//! MetaWorld evaluation: the policy is served in-process over the openpi protocol on a loopback
//! port, and the project's Python client (`python -m maniflow_envs.eval`) runs the episodes.
//! One server lives for as long as this value: periodic evaluation during training swaps each
//! new EMA policy into it instead of restarting it.

use std::net::TcpListener;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use burn::tensor::Device;
use maniflow::features::{keys, FeatureKind};
use maniflow::rollout::execution::Execution as Realtime;
use maniflow::Policy;
use maniflow_serve::{Execution, PolicyServer, ServerConfig};

/// Points per MetaWorld cloud (the DP3 pipeline of `maniflow_envs.metaworld_pc`).
pub const POINTS: i64 = 512;

/// An in-process policy server on a free loopback port, stopped when dropped.
pub struct MetaWorldEvaluator {
    server: Arc<PolicyServer>,
    /// Side of the camera images the client sends (image policies), or `None` for clouds.
    image_size: Option<usize>,
    port: u16,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// How the client executes chunks (sync by default).
    execution: Realtime,
    /// Where the client writes Rerun recordings, and of how many episodes.
    recording: Option<(std::path::PathBuf, usize)>,
}

impl MetaWorldEvaluator {
    /// Starts serving `policy` with `steps` Euler steps.
    pub fn start(policy: Policy, steps: usize, device: Device) -> Result<Self> {
        let image_size = image_size_of(&policy)?;
        let cfg = ServerConfig {
            max_message_bytes: 64 << 20,
            n_points: POINTS,
            ..ServerConfig::new(steps, Execution::Chunk)
        };
        let server = Arc::new(PolicyServer::new(policy, device, cfg));
        let listener = TcpListener::bind("127.0.0.1:0").context("binding a loopback port")?;
        let port = listener.local_addr()?.port();
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st) = (server.clone(), stop.clone());
        let thread = Some(
            std::thread::Builder::new()
                .name("maniflow-eval-server".into())
                .spawn(move || s.serve(listener, st))
                .context("starting the evaluation server thread")?,
        );
        Ok(Self {
            server,
            image_size,
            port,
            stop,
            thread,
            execution: Realtime::default(),
            recording: None,
        })
    }

    /// Executes chunks as `execution` says from now on (the client's `--execution`, `--delay`).
    pub fn set_execution(&mut self, execution: Realtime) {
        self.execution = execution;
    }

    /// Records the first `episodes` episodes of each run into `dir` (the client's `--record`,
    /// `maniflow_envs.recording`), or nothing.
    pub fn set_recording(&mut self, recording: Option<(std::path::PathBuf, usize)>) {
        self.recording = recording;
    }

    /// Serves `policy` with `steps` Euler steps from now on.
    pub fn swap(&self, policy: Policy, steps: usize) {
        self.server.swap(policy, steps);
    }

    /// Runs `episodes` episodes of `task` (episode i: seed `seed + i`) with the served policy;
    /// writes the client's JSON report to `out` and returns it.
    pub fn run(
        &self,
        task: &str,
        episodes: usize,
        seed: u64,
        out: &Path,
        quiet: bool,
    ) -> Result<serde_json::Value> {
        let mut args: Vec<String> = vec![
            "--task".into(),
            task.into(),
            "--episodes".into(),
            episodes.to_string(),
            "--seed".into(),
            seed.to_string(),
            "--port".into(),
            self.port.to_string(),
            "--out".into(),
            out.display().to_string(),
        ];
        if quiet {
            args.push("--quiet".into());
        }
        if let Some(n) = self.image_size {
            args.extend(["--image-size".into(), n.to_string()]);
        }
        if self.execution != Realtime::default() {
            args.extend([
                "--execution".into(),
                self.execution.mode.name().into(),
                "--delay".into(),
                self.execution.delay.to_string(),
            ]);
        }
        if let Some((dir, episodes)) = &self.recording {
            args.extend([
                "--record".into(),
                dir.display().to_string(),
                "--record-episodes".into(),
                episodes.to_string(),
            ]);
        }
        let ran = crate::python::run_module("maniflow_envs.eval", &args);
        let text = std::fs::read_to_string(out)
            .with_context(|| format!("reading the evaluation report {}", out.display()));
        let report: serde_json::Value = match (ran, text) {
            (Ok(()), Ok(text)) => {
                serde_json::from_str(&text).with_context(|| format!("parsing {}", out.display()))?
            }
            (Err(e), _) | (Ok(()), Err(e)) => return Err(e),
        };
        Ok(report)
    }
}

/// The camera image side an image policy expects from the MetaWorld client (which sends one
/// square `image`), or `None` for a point-cloud policy.
fn image_size_of(policy: &Policy) -> Result<Option<usize>> {
    let features = policy.features();
    let cameras: Vec<_> = features.of_kind(FeatureKind::Rgb).collect();
    match cameras.as_slice() {
        [] => Ok(None),
        [cam] if cam.name == keys::IMAGE && cam.shape[0] == cam.shape[1] => Ok(Some(cam.shape[0])),
        _ => anyhow::bail!(
            "the MetaWorld client sends one square camera image called `{}`; this policy reads {}",
            keys::IMAGE,
            cameras
                .iter()
                .map(|c| format!("`{}` {:?}", c.name, c.shape))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

impl Drop for MetaWorldEvaluator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
