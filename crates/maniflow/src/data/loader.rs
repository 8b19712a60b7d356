//! Turns a replay buffer into normalised training samples and serves shuffled batches from a
//! background thread, so the training step never waits on data.
//!
//! Every batch is a pure function of (seed, epoch, batch index): the order of an epoch is a
//! seeded permutation, so a resumed run sees exactly the batches an uninterrupted run would.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, Receiver};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use super::normalizer::{ChannelNormalizer, Normalizer};
use super::replay_buffer::ReplayBuffer;
use super::sampler::{split_episodes, SequenceSampler, Window};
use crate::config::{Config, DataSampling};
use crate::error::{Error, Result};
use crate::features::frames::check_shape;
use crate::features::kind::{BatchContext, FrameSource};
use crate::features::text::InstructionEmbedder;
use crate::features::{keys, FeatureFrames};
use crate::rng::{stream_seed, Stream};
use crate::weights::HostTensor;

/// A batch of normalised samples: every feature's network input and the action chunks, each a
/// host tensor whose first axis is the sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Number of samples.
    pub size: usize,
    /// Each observation feature by name, `[size, ...]` as its kind's sample shape says:
    /// `[size, n_obs_steps, frame_len]` per step (point clouds: `[fps_points, point_channels]`
    /// flattened, see `EncoderConfig::fps_points`; vectors: `[dim]`), `[size, tokens, width]`
    /// once per sample for a language feature (the episode's instruction embedding).
    pub features: BTreeMap<String, HostTensor>,
    /// `[size, horizon, action_dim]`.
    pub action: HostTensor,
}

impl Batch {
    /// The batch split into `n` consecutive parts of rows (sizes differ by at most one, the
    /// larger first), for data-parallel shards. `n` is clamped to `1..=size`.
    pub fn split(&self, n: usize) -> Vec<Batch> {
        let n = n.clamp(1, self.size.max(1));
        let (base, extra) = (self.size / n, self.size % n);
        let mut start = 0;
        (0..n)
            .map(|i| {
                let rows = base + usize::from(i < extra);
                let cut = |v: &HostTensor| {
                    let per_row = v.data.len() / self.size.max(1);
                    let mut shape = v.shape.clone();
                    shape[0] = rows;
                    HostTensor::new(
                        shape,
                        v.data[start * per_row..(start + rows) * per_row].to_vec(),
                    )
                };
                let part = Batch {
                    size: rows,
                    features: self
                        .features
                        .iter()
                        .map(|(name, v)| (name.clone(), cut(v)))
                        .collect(),
                    action: cut(&self.action),
                };
                start += rows;
                part
            })
            .collect()
    }
}

/// Normalised, preprocessed frames of a replay buffer plus its train / validation windows.
#[derive(Debug)]
pub struct TrainingData {
    /// Normaliser fitted on the whole buffer.
    pub normalizer: Normalizer,
    /// Preprocessed frames of each observation feature, by feature name.
    pub frames: BTreeMap<String, FeatureFrames>,
    /// `[T, action_dim]`, normalised.
    pub action: Vec<f32>,
    /// Training windows.
    pub train: SequenceSampler,
    /// Validation windows.
    pub val: SequenceSampler,
    /// Number of episodes in the buffer.
    pub n_episodes: usize,
    /// Each feature's network input per sample in a batch (its kind's sample shape).
    sample_shapes: BTreeMap<String, Vec<usize>>,
    cfg: Config,
}

impl TrainingData {
    /// Loads the buffer at `path`, checks its shapes against `cfg`, fits the normaliser and
    /// preprocesses every frame.
    pub fn load(path: &Path, cfg: &Config) -> Result<Self> {
        Self::from_buffer(&Self::open(path, cfg)?, cfg)
    }

    /// Reads the arrays of `path` the config's features and actions need.
    fn open(path: &Path, cfg: &Config) -> Result<ReplayBuffer> {
        let features = cfg.observation_features();
        let (mut keys, image_keys) = features.dataset_arrays();
        keys.push(&cfg.data.action_key);
        super::source::open_dataset(path, &keys, &image_keys)
    }

    /// Loads several buffers as one training set (see [`TrainingData::from_buffers`]).
    pub fn load_many(
        paths: &[PathBuf],
        cfg: &Config,
        language: Option<&InstructionEmbedder>,
    ) -> Result<Self> {
        let bufs = paths
            .iter()
            .map(|p| Self::open(p, cfg))
            .collect::<Result<Vec<_>>>()?;
        Self::from_buffers(bufs, cfg, language)
    }

    /// Several buffers (e.g. one per task) as one training set: their episodes one after the
    /// other, one normaliser fitted over all of them (as the authors' multi-task loader), the
    /// validation split drawn over all episodes, and batches drawn as `data.sampling` says.
    /// A language policy's instructions are embedded by `language`, once each.
    pub fn from_buffers(
        bufs: Vec<ReplayBuffer>,
        cfg: &Config,
        language: Option<&InstructionEmbedder>,
    ) -> Result<Self> {
        let episodes: Vec<usize> = bufs.iter().map(|b| b.n_episodes()).collect();
        let mut data = Self::from_buffer_with(&ReplayBuffer::concat(bufs)?, cfg, language)?;
        if cfg.data.sampling == DataSampling::Balanced && episodes.len() > 1 {
            // Dataset of each episode, then each dataset's windows cycled up to the largest count.
            let ends: Vec<usize> = episodes
                .iter()
                .scan(0, |acc, n| {
                    *acc += n;
                    Some(*acc)
                })
                .collect();
            let dataset_of = |episode: usize| ends.iter().position(|&e| episode < e).unwrap_or(0);
            let mut by_dataset: Vec<Vec<Window>> = vec![Vec::new(); episodes.len()];
            for w in data.train.windows.drain(..) {
                by_dataset[dataset_of(w.episode)].push(w);
            }
            let most = by_dataset.iter().map(Vec::len).max().unwrap_or(0);
            for windows in &by_dataset {
                if !windows.is_empty() {
                    data.train
                        .windows
                        .extend(windows.iter().cycle().take(most).cloned());
                }
            }
        }
        Ok(data)
    }

    /// As [`load`](Self::load), from a buffer already in memory (a policy without language).
    pub fn from_buffer(buf: &ReplayBuffer, cfg: &Config) -> Result<Self> {
        Self::from_buffer_with(buf, cfg, None)
    }

    /// As [`from_buffer`](Self::from_buffer), embedding a language policy's instructions with
    /// `language`.
    pub fn from_buffer_with(
        buf: &ReplayBuffer,
        cfg: &Config,
        language: Option<&InstructionEmbedder>,
    ) -> Result<Self> {
        let p = &cfg.policy;
        let d = &cfg.data;
        let mode = d.normalizer;
        let ac = buf.get(&d.action_key)?;
        check_shape(
            &buf.path,
            &d.action_key,
            &ac.shape,
            &[Some(p.action_dim)],
            &format!("policy.action_dim = {}", p.action_dim),
        )?;
        let mut normalizer = Normalizer::default();
        let mut frames = BTreeMap::new();
        let mut sample_shapes = BTreeMap::new();
        let settings = cfg.feature_settings();
        let src = FrameSource {
            buf,
            settings: &settings,
            text: language,
        };
        for f in cfg.observation_features().iter() {
            let (frame, norm) = f.kind.spec().training_frames(f, &src)?;
            if let Some(norm) = norm {
                normalizer.keys.insert(f.name.clone(), norm);
            }
            frames.insert(f.name.clone(), frame);
            let shape = f.kind.spec().sample_shape(f, p.n_obs_steps, &settings);
            sample_shapes.insert(f.name.clone(), shape);
        }
        let ac_norm = ChannelNormalizer::fit(&ac.data, p.action_dim, mode);
        ac_norm.check_fitted().map_err(|reason| Error::Dataset {
            path: buf.path.join("data").join(&d.action_key),
            reason,
        })?;
        let mut action = ac.data.clone();
        ac_norm.normalize_in_place(&mut action, p.action_dim);
        normalizer.keys.insert(keys::ACTION.into(), ac_norm);
        let (train_eps, val_eps) =
            split_episodes(buf.n_episodes(), d.val_ratio, d.max_train_episodes, d.seed);
        let (pb, pa) = (p.n_obs_steps - 1, p.n_action_steps - 1);
        let train = SequenceSampler::new(&buf.episode_ends, &train_eps, p.horizon, pb, pa);
        let val = SequenceSampler::new(&buf.episode_ends, &val_eps, p.horizon, pb, pa);
        if train.is_empty() {
            return Err(Error::Dataset { path: buf.path.clone(), reason: "no training windows (episodes too short or none left after the validation split)".into() });
        }
        Ok(Self {
            normalizer,
            frames,
            action,
            train,
            val,
            n_episodes: buf.n_episodes(),
            sample_shapes,
            cfg: cfg.clone(),
        })
    }

    /// Optimiser steps per epoch (full batches; one partial batch if the data is smaller).
    pub fn steps_per_epoch(&self) -> usize {
        (self.train.len() / self.cfg.train.batch_size).max(1)
    }

    /// Assembles the batch of `windows`. Training batches pass `rngs` = (proprioception mask,
    /// image augmentation): proprioception is zeroed with the configured probability and images
    /// are augmented; validation batches get the inference preprocessing.
    pub fn assemble(
        &self,
        windows: &[&Window],
        rngs: Option<(&mut rand::rngs::StdRng, &mut rand::rngs::StdRng)>,
    ) -> Batch {
        let (mask_rng, mut aug_rng) = match rngs {
            Some((m, a)) => (Some(m), Some(a)),
            None => (None, None),
        };
        let p = &self.cfg.policy;
        let settings = self.cfg.feature_settings();
        let da = p.action_dim;
        let n = windows.len();
        // Every feature's values for the whole batch.
        let mut out: BTreeMap<&str, Vec<f32>> = self
            .sample_shapes
            .iter()
            .map(|(name, shape)| {
                (
                    name.as_str(),
                    Vec::with_capacity(n * shape.iter().product::<usize>()),
                )
            })
            .collect();
        let mut action = Vec::with_capacity(n * p.horizon * da);
        let mut mask_rng = mask_rng;
        for w in windows {
            // Proprioception masking zeroes every maskable feature of the sample.
            let masked = match mask_rng.as_deref_mut() {
                Some(rng) if self.cfg.encoder.proprio_mask_prob > 0.0 => {
                    rng.random::<f64>() < self.cfg.encoder.proprio_mask_prob
                }
                _ => false,
            };
            let mut ctx = BatchContext {
                settings: &settings,
                masked,
                augment: aug_rng.as_deref_mut(),
            };
            for (name, f) in &self.frames {
                let values = out.get_mut(name.as_str()).expect("one buffer per feature");
                f.kind
                    .spec()
                    .batch_sample(f, &w.frames, p.n_obs_steps, &mut ctx, values);
            }
            for &t in &w.frames {
                action.extend_from_slice(&self.action[t * da..(t + 1) * da]);
            }
        }
        let with_batch = |shape: &[usize]| [&[n][..], shape].concat();
        Batch {
            size: n,
            features: out
                .into_iter()
                .map(|(name, values)| {
                    let shape = with_batch(&self.sample_shapes[name]);
                    (name.to_string(), HostTensor::new(shape, values))
                })
                .collect(),
            action: HostTensor::new(vec![n, p.horizon, da], action),
        }
    }

    /// The training batch number `index` of `epoch`.
    pub fn train_batch(&self, epoch: usize, index: usize) -> Batch {
        let mut order: Vec<usize> = (0..self.train.len()).collect();
        let seed = self.cfg.train.seed;
        order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(stream_seed(
            seed,
            Stream::Shuffle,
            epoch as u64,
            0,
        )));
        let bs = self.cfg.train.batch_size.min(order.len());
        let chosen: Vec<&Window> = order[index * bs..(index + 1) * bs]
            .iter()
            .map(|&i| &self.train.windows[i])
            .collect();
        let (e, i) = (epoch as u64, index as u64);
        let mut rng =
            rand::rngs::StdRng::seed_from_u64(stream_seed(seed, Stream::ProprioMask, e, i));
        let mut aug = rand::rngs::StdRng::seed_from_u64(stream_seed(seed, Stream::Augment, e, i));
        self.assemble(&chosen, Some((&mut rng, &mut aug)))
    }

    /// Validation batches (in order, no masking).
    pub fn val_batches(&self) -> Vec<Batch> {
        let bs = self.cfg.train.batch_size;
        let all: Vec<&Window> = self.val.windows.iter().collect();
        all.chunks(bs).map(|c| self.assemble(c, None)).collect()
    }
}

/// Background producer of training batches, in step order from a starting step.
pub struct BatchLoader {
    rx: Receiver<(usize, usize, Batch)>,
    handle: Option<JoinHandle<()>>,
}

impl BatchLoader {
    /// Starts producing batches for global steps `start_step..end_step`.
    pub fn start(data: Arc<TrainingData>, start_step: usize, end_step: usize) -> Result<Self> {
        let (tx, rx) = bounded(4);
        let spe = data.steps_per_epoch();
        let handle = std::thread::Builder::new()
            .name("maniflow-data".into())
            .spawn(move || {
                for step in start_step..end_step {
                    let (epoch, index) = (step / spe, step % spe);
                    if tx
                        .send((epoch, index, data.train_batch(epoch, index)))
                        .is_err()
                    {
                        return;
                    }
                }
            })
            .map_err(|e| Error::Loader {
                reason: format!("cannot start the data thread: {e}"),
            })?;
        Ok(Self {
            rx,
            handle: Some(handle),
        })
    }

    /// The next batch with its (epoch, index in epoch). If the data thread stopped (it panicked,
    /// or the step range is exhausted) the error carries its panic message.
    pub fn next_batch(&mut self) -> Result<(usize, usize, Batch)> {
        match self.rx.recv() {
            Ok(b) => Ok(b),
            Err(_) => {
                let reason = match self.handle.take().map(|h| h.join()) {
                    Some(Err(panic)) => panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "it panicked".into()),
                    _ => "no more batches in the step range".into(),
                };
                Err(Error::Loader { reason })
            }
        }
    }
}

impl Drop for BatchLoader {
    fn drop(&mut self) {
        // Unblock the producer by dropping the receiver first, then join.
        let (_, rx) = bounded(0);
        self.rx = rx;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Builds a small synthetic replay buffer for tests and the README's first command: a point
/// "object" on a table moves at constant speed towards a goal marker (both visible in the point
/// cloud); actions are the object's velocity, the state is its position. The action direction is
/// only known from the point cloud, so a policy must use it. Deterministic in `seed`.
pub fn synthetic_buffer(
    n_episodes: usize,
    episode_len: usize,
    n_points: usize,
    action_dim: usize,
    state_dim: usize,
    seed: u64,
) -> BTreeMap<String, super::ArrayF32> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let t_total = n_episodes * episode_len;
    let mut pc = Vec::with_capacity(t_total * n_points * 3);
    let mut st = Vec::with_capacity(t_total * state_dim);
    let mut ac = Vec::with_capacity(t_total * action_dim);
    for _ in 0..n_episodes {
        let mut pos = [
            rng.random_range(-0.5f32..0.5),
            rng.random_range(-0.5f32..0.5),
        ];
        let goal = [
            rng.random_range(-0.5f32..0.5),
            rng.random_range(-0.5f32..0.5),
        ];
        for _ in 0..episode_len {
            let (dx, dy) = (goal[0] - pos[0], goal[1] - pos[1]);
            let dist = (dx * dx + dy * dy).sqrt();
            let speed = dist.min(0.04);
            let vel = if dist > 1e-6 {
                [dx / dist * speed, dy / dist * speed]
            } else {
                [0.0, 0.0]
            };
            for i in 0..n_points {
                // Half the points on the object (a small disc), half on the goal marker.
                let (cx, cy, z) = if i % 2 == 0 {
                    (pos[0], pos[1], 0.05)
                } else {
                    (goal[0], goal[1], 0.0)
                };
                let a = i as f32 * 2.399;
                let r = 0.03 * ((i / 2) as f32 / n_points as f32).sqrt();
                pc.extend([cx + r * a.cos(), cy + r * a.sin(), z]);
            }
            st.extend((0..state_dim).map(|j| pos.get(j).copied().unwrap_or(0.0)));
            ac.extend((0..action_dim).map(|j| vel.get(j).copied().unwrap_or(0.0)));
            pos = [pos[0] + vel[0], pos[1] + vel[1]];
        }
    }
    let mut arrays = BTreeMap::new();
    let arr = |shape: Vec<usize>, data: Vec<f32>| super::ArrayF32 {
        shape,
        data,
        stored_dtype: "float32".into(),
    };
    arrays.insert(
        keys::DATA_POINT_CLOUD.into(),
        arr(vec![t_total, n_points, 3], pc),
    );
    arrays.insert(keys::DATA_STATE.into(), arr(vec![t_total, state_dim], st));
    arrays.insert(keys::DATA_ACTION.into(), arr(vec![t_total, action_dim], ac));
    arrays
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_data() -> TrainingData {
        let cfg = Config::load("tiny", &[]).unwrap();
        let arrays = synthetic_buffer(6, 20, 24, 2, 3, 0);
        let ends: Vec<usize> = (1..=6).map(|i| i * 20).collect();
        let buf = ReplayBuffer {
            path: "mem".into(),
            episode_ends: ends,
            arrays,
            ..Default::default()
        };
        TrainingData::from_buffer(&buf, &cfg).unwrap()
    }

    #[test]
    fn split_keeps_every_row_once_in_order() {
        let batch = tiny_data().train_batch(0, 0);
        let parts = batch.split(5);
        let sizes: Vec<usize> = parts.iter().map(|p| p.size).collect();
        let (base, extra) = (batch.size / 5, batch.size % 5);
        let expected: Vec<usize> = (0..5).map(|i| base + usize::from(i < extra)).collect();
        assert_eq!(sizes, expected);
        let joined = |f: &dyn Fn(&Batch) -> &HostTensor| -> Vec<f32> {
            parts.iter().flat_map(|p| f(p).data.clone()).collect()
        };
        assert_eq!(joined(&|p| &p.action), batch.action.data);
        for p in &parts {
            assert_eq!(p.action.shape, vec![p.size, 4, 2]);
        }
        for name in batch.features.keys() {
            assert_eq!(
                joined(&|p| &p.features[name]),
                batch.features[name].data,
                "{name}"
            );
            assert_eq!(parts[0].features[name].shape[0], parts[0].size, "{name}");
        }
        assert_eq!(batch.split(0).len(), 1);
        assert_eq!(batch.split(batch.size + 3).len(), batch.size);
    }

    fn buffer(name: &str, episodes: usize, action_shift: f32, seed: u64) -> ReplayBuffer {
        let mut arrays = synthetic_buffer(episodes, 20, 24, 2, 3, seed);
        let ac = arrays.get_mut("action").unwrap();
        ac.data.iter_mut().for_each(|v| *v += action_shift);
        ReplayBuffer {
            path: name.into(),
            episode_ends: (1..=episodes).map(|i| i * 20).collect(),
            arrays,
            ..Default::default()
        }
    }

    #[test]
    fn several_datasets_share_one_normaliser_and_are_drawn_as_configured() {
        let mut cfg = Config::load("tiny", &["data.val_ratio=0.0".to_string()]).unwrap();
        let data = TrainingData::from_buffers(
            vec![buffer("a", 6, 0.0, 0), buffer("b", 2, 10.0, 1)],
            &cfg,
            None,
        )
        .unwrap();
        assert_eq!(data.n_episodes, 8);
        // One normaliser over both: the action range spans dataset a (|v| <= 0.04) and b (+10).
        let norm = data.normalizer.get("action").unwrap();
        let mut ends = vec![-1.0, -1.0, 1.0, 1.0];
        norm.unnormalize_in_place(&mut ends);
        let (lo, hi) = (ends[0], ends[2]);
        assert!(lo < 0.0 && hi > 9.9, "action range [{lo}, {hi}]");
        // Proportional: every window once; episodes 6 and 7 are dataset b.
        let from_b = |d: &TrainingData| d.train.windows.iter().filter(|w| w.episode >= 6).count();
        let per_episode = data.train.len() / 8;
        assert_eq!(from_b(&data), 2 * per_episode);
        // Balanced: b's windows repeated up to a's count.
        cfg.data.sampling = DataSampling::Balanced;
        let balanced = TrainingData::from_buffers(
            vec![buffer("a", 6, 0.0, 0), buffer("b", 2, 10.0, 1)],
            &cfg,
            None,
        )
        .unwrap();
        assert_eq!(from_b(&balanced), 6 * per_episode);
        assert_eq!(balanced.train.len(), 12 * per_episode);
        // Datasets whose arrays disagree are refused, naming the second one and the array.
        let mut other = buffer("c", 2, 0.0, 2);
        let st = other.arrays.get_mut("state").unwrap();
        st.shape[1] = 1;
        st.data.truncate(st.shape[0]);
        let e = TrainingData::from_buffers(vec![buffer("a", 6, 0.0, 0), other], &cfg, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("c/data/state") && e.contains("frames of shape [1]"),
            "{e}"
        );
    }

    #[test]
    fn batches_are_deterministic_and_normalised() {
        let data = tiny_data();
        let a = data.train_batch(3, 1);
        assert_eq!(a, data.train_batch(3, 1));
        assert_ne!(a, data.train_batch(4, 1));
        assert_eq!(a.action.shape, vec![32, 4, 2]);
        let points = &a.features["point_cloud"];
        assert_eq!(points.shape, vec![32, 2, 16 * 3]);
        assert_eq!(a.features["agent_pos"].shape, vec![32, 2, 3]);
        assert!(a.action.data.iter().all(|v| (-1.0001..=1.0001).contains(v)));
        assert!(points.data.iter().all(|v| (-1.0001..=1.0001).contains(v)));
    }

    #[test]
    fn loader_thread_serves_steps_in_order() {
        let data = Arc::new(tiny_data());
        let spe = data.steps_per_epoch();
        let mut loader = BatchLoader::start(data.clone(), 2, 2 + spe + 1).unwrap();
        let (e, i, b) = loader.next_batch().unwrap();
        assert_eq!((e, i), (2 / spe, 2 % spe));
        assert_eq!(b, data.train_batch(e, i));
        drop(loader);
    }

    /// Issue 10, class 2: a failing data thread surfaces its own message as an error (not a
    /// second panic in the trainer), and clouds of 0 points are refused at load.
    #[test]
    fn loader_failure_and_empty_clouds_are_errors() {
        let mut broken = tiny_data();
        broken
            .frames
            .get_mut("point_cloud")
            .unwrap()
            .data
            .truncate(3);
        let mut loader = BatchLoader::start(Arc::new(broken), 0, 1).unwrap();
        let e = loader.next_batch().unwrap_err().to_string();
        assert!(
            e.contains("data loader thread failed") && e.contains("out of range"),
            "{e}"
        );
        let cfg = Config::load("tiny", &[]).unwrap();
        let mut arrays = synthetic_buffer(2, 10, 8, 2, 3, 0);
        arrays.insert(
            "point_cloud".into(),
            crate::data::ArrayF32 {
                shape: vec![20, 0, 3],
                data: vec![],
                stored_dtype: "float32".into(),
            },
        );
        let buf = ReplayBuffer {
            path: "mem".into(),
            episode_ends: vec![10, 20],
            arrays,
            ..Default::default()
        };
        let e = TrainingData::from_buffer(&buf, &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("point_cloud") && e.contains("0 points"), "{e}");
    }

    /// Issue 10: actions near the f32 limit are a dataset error naming the array, not a
    /// normaliser that maps every action to one value.
    #[test]
    fn values_too_large_to_normalise_name_the_array() {
        let cfg = Config::load("tiny", &[]).unwrap();
        let mut arrays = synthetic_buffer(2, 10, 8, 2, 3, 0);
        arrays.get_mut("action").unwrap().data[0] = 3.0e38;
        arrays.get_mut("action").unwrap().data[2] = -3.0e38;
        let buf = ReplayBuffer {
            path: "mem".into(),
            episode_ends: vec![10, 20],
            arrays,
            ..Default::default()
        };
        let e = TrainingData::from_buffer(&buf, &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("data/action") && e.contains("float32"), "{e}");
    }

    #[test]
    fn shape_mismatch_names_key() {
        let cfg = Config::load("tiny", &["policy.action_dim=3".into()]).unwrap();
        let arrays = synthetic_buffer(2, 10, 8, 2, 3, 0);
        let buf = ReplayBuffer {
            path: "mem".into(),
            episode_ends: vec![10, 20],
            arrays,
            ..Default::default()
        };
        let err = TrainingData::from_buffer(&buf, &cfg)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("data/action") && err.contains("action_dim = 3"),
            "{err}"
        );
    }
}
