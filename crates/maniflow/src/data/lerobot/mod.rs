//! LeRobot datasets (`LeRobotDataset` v3.0, and v2.1) as a dataset source: `meta/info.json`
//! (the feature table, `fps`, the path templates), the frames in `data/` parquet files (several
//! episodes per file in v3.0, one per file in v2.1), the episodes' tasks (`meta/tasks.parquet`,
//! v2.1 `meta/tasks.jsonl`) as instructions, and the cameras as MP4 files (v3.0: several
//! episodes per file, located by `meta/episodes/` parquet rows with their timestamps; v2.1: one
//! file per episode), decoded with ffmpeg.
//!
//! A config maps the dataset's features onto the policy's by `key`: `[features.agent_pos] key =
//! "observation.state"`, `[features.front] kind = "rgb", key = "observation.images.front"`; the
//! actions are the feature `action`. Images stored in parquet (`dtype = "image"`) are not read
//! yet. [`write_lerobot`] writes v3.0 datasets.

mod table;
mod video;
mod write;

pub use write::{all_features, lerobot_name, write_lerobot, LeRobotFeature};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::replay_buffer::{dataset_err, ReplayBuffer};
use super::source::{ArraySummary, DatasetSource, DatasetSummary};
use super::{ArrayF32, ArrayU8};
use crate::error::Result;

/// The `LeRobotDataset` format (v3.0 and v2.1).
#[derive(Debug, Clone, Copy, Default)]
pub struct LeRobotSource;

/// The parts of `meta/info.json` maniflow reads.
#[derive(Debug, Clone, Deserialize)]
struct Info {
    codebase_version: String,
    fps: f64,
    features: BTreeMap<String, FeatureInfo>,
    data_path: String,
    #[serde(default)]
    video_path: Option<String>,
    #[serde(default = "default_chunks_size")]
    chunks_size: usize,
    #[serde(default)]
    total_frames: Option<usize>,
}

fn default_chunks_size() -> usize {
    1000
}

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, Deserialize)]
struct FeatureInfo {
    dtype: String,
    #[serde(default)]
    shape: Vec<usize>,
}

/// The columns every LeRobot frame has besides its features.
const BOOKKEEPING: &[&str] = &[
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

impl Info {
    fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta").join("info.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| dataset_err(&path, format!("cannot read: {e}")))?;
        let info: Info = serde_json::from_str(&text)
            .map_err(|e| dataset_err(&path, format!("not a LeRobot info.json: {e}")))?;
        if !matches!(info.version(), Some(2) | Some(3)) {
            return Err(dataset_err(
                &path,
                format!(
                    "codebase_version `{}`: maniflow reads LeRobot v2.1 and v3.0 datasets",
                    info.codebase_version
                ),
            ));
        }
        if !(info.fps.is_finite() && info.fps > 0.0) {
            return Err(dataset_err(&path, format!("fps {} must be > 0", info.fps)));
        }
        Ok(info)
    }

    /// The major version (2 for v2.1, 3 for v3.0).
    fn version(&self) -> Option<u32> {
        match self.codebase_version.as_str() {
            "v2.1" => Some(2),
            v if v.starts_with("v3.") => Some(3),
            _ => None,
        }
    }

    /// The feature `key`, or an error naming info.json and the features there are.
    fn feature(&self, root: &Path, key: &str) -> Result<&FeatureInfo> {
        self.features.get(key).ok_or_else(|| {
            dataset_err(
                &root.join("meta").join("info.json"),
                format!(
                    "has no feature `{key}` (a config's `key` names one of: {})",
                    self.features
                        .keys()
                        .filter(|k| !BOOKKEEPING.contains(&k.as_str()))
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })
    }

    /// The numeric (non-camera) features.
    fn numeric(&self) -> impl Iterator<Item = (&String, &FeatureInfo)> {
        self.features.iter().filter(|(k, f)| {
            !BOOKKEEPING.contains(&k.as_str())
                && !matches!(f.dtype.as_str(), "video" | "image" | "string")
        })
    }
}

/// `template` with each `{name}` or `{name:03d}` replaced by `values[name]`.
fn format_template(template: &str, values: &[(&str, usize)]) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        match values.iter().find(|(n, _)| *n == name) {
            Some((_, v)) => {
                let width: usize = spec
                    .trim_end_matches('d')
                    .trim_start_matches('0')
                    .parse()
                    .unwrap_or(0);
                out.push_str(&format!("{v:0width$}"));
            }
            None => out.push_str(&rest[open..open + close + 1]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

/// Every `.parquet` file under `dir`, in path order.
fn parquet_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// The frames' bookkeeping and the requested numeric columns of every data file.
struct Frames {
    episode: Vec<i64>,
    task: Vec<i64>,
    columns: BTreeMap<String, Vec<f32>>,
}

fn read_frames(root: &Path, info: &Info, keys: &[&str]) -> Result<Frames> {
    let files = parquet_files(&root.join("data"));
    if files.is_empty() {
        return Err(dataset_err(
            &root.join("data"),
            format!(
                "holds no parquet file (info.json's data_path `{}` points nowhere)",
                info.data_path
            ),
        ));
    }
    let mut frames = Frames {
        episode: Vec::new(),
        task: Vec::new(),
        columns: keys.iter().map(|k| (k.to_string(), Vec::new())).collect(),
    };
    let mut index = Vec::new();
    for file in &files {
        let mut wanted: Vec<&str> = vec!["episode_index", "index"];
        wanted.extend(keys);
        let batches = table::read_columns(file, &wanted, &["task_index"])?;
        let has_task = table::column_names(&batches)
            .iter()
            .any(|c| c == "task_index");
        index.extend(table::i64_column(&batches, "index", file)?);
        let ep = table::i64_column(&batches, "episode_index", file)?;
        let n = ep.len();
        frames.episode.extend(ep);
        if has_task {
            frames
                .task
                .extend(table::i64_column(&batches, "task_index", file)?);
        }
        for k in keys {
            let width: usize = info
                .feature(root, k)?
                .shape
                .iter()
                .product::<usize>()
                .max(1);
            let v = table::f32_rows(&batches, k, width, file)?;
            if v.len() != n * width {
                return Err(dataset_err(
                    file,
                    format!(
                        "column `{k}` has {} values for {n} rows of {width}",
                        v.len()
                    ),
                ));
            }
            frames.columns.get_mut(*k).unwrap().extend(v);
        }
    }
    // Frames in the dataset's global order (`index`), which the files hold in order.
    if index.windows(2).any(|w| w[1] != w[0] + 1) || index.first().is_some_and(|&i| i != 0) {
        return Err(dataset_err(
            &root.join("data"),
            "the frames' `index` column is not 0, 1, 2, ... across the data files in path order",
        ));
    }
    if let Some(total) = info.total_frames {
        if total != index.len() {
            return Err(dataset_err(
                &root.join("meta").join("info.json"),
                format!(
                    "total_frames is {total}, the data files hold {}",
                    index.len()
                ),
            ));
        }
    }
    if !frames.task.is_empty() && frames.task.len() != frames.episode.len() {
        return Err(dataset_err(
            &root.join("data"),
            "some data files have a `task_index` column and others not",
        ));
    }
    Ok(frames)
}

/// Cumulative episode ends of the frames' `episode_index` (each episode's frames contiguous),
/// and each episode's index.
fn episode_ends(root: &Path, episode: &[i64]) -> Result<(Vec<usize>, Vec<i64>)> {
    let mut ends = Vec::new();
    let mut ids = Vec::new();
    for (i, w) in episode.windows(2).enumerate() {
        if w[1] != w[0] {
            if ids.contains(&w[1]) {
                return Err(dataset_err(
                    &root.join("data"),
                    format!("episode {} continues after another episode began", w[1]),
                ));
            }
            ids.push(w[0]);
            ends.push(i + 1);
        }
    }
    if let Some(&last) = episode.last() {
        ids.push(last);
        ends.push(episode.len());
    }
    Ok((ends, ids))
}

/// The task text of every `task_index`.
fn tasks(root: &Path, info: &Info) -> Result<BTreeMap<i64, String>> {
    let meta = root.join("meta");
    let mut out = BTreeMap::new();
    if info.version() == Some(3) {
        let file = meta.join("tasks.parquet");
        if !file.is_file() {
            return Ok(out);
        }
        let batches = table::read_columns(&file, &[], &[])?;
        let names = table::column_names(&batches);
        let text = ["task", "__index_level_0__"]
            .into_iter()
            .find(|c| names.iter().any(|n| n == c))
            .ok_or_else(|| dataset_err(&file, "has no `task` column"))?;
        let idx = table::i64_column(&batches, "task_index", &file)?;
        let texts = table::string_column(&batches, text, &file)?;
        out.extend(idx.into_iter().zip(texts));
    } else {
        let file = meta.join("tasks.jsonl");
        let Ok(text) = std::fs::read_to_string(&file) else {
            return Ok(out);
        };
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            #[derive(Deserialize)]
            struct Task {
                task_index: i64,
                task: String,
            }
            let t: Task = serde_json::from_str(line)
                .map_err(|e| dataset_err(&file, format!("line {}: {e}", i + 1)))?;
            out.insert(t.task_index, t.task);
        }
    }
    Ok(out)
}

/// Where each episode's frames of camera `key` are: the video file and its first frame.
fn video_locations(
    root: &Path,
    info: &Info,
    key: &str,
    episodes: &[i64],
) -> Result<Vec<(PathBuf, usize)>> {
    let template = info.video_path.as_deref().ok_or_else(|| {
        dataset_err(
            &root.join("meta").join("info.json"),
            format!("feature `{key}` is a video but info.json has no `video_path`"),
        )
    })?;
    if info.version() == Some(2) {
        return Ok(episodes
            .iter()
            .map(|&e| {
                let e = e as usize;
                let rel = format_template(
                    template,
                    &[
                        ("episode_chunk", e / info.chunks_size),
                        ("episode_index", e),
                    ],
                )
                .replace("{video_key}", key);
                (root.join(rel), 0)
            })
            .collect());
    }
    // v3.0: the episodes table says which file holds each episode, from which timestamp.
    let dir = root.join("meta").join("episodes");
    let files = parquet_files(&dir);
    if files.is_empty() {
        return Err(dataset_err(
            &dir,
            "holds no parquet file (v3.0 episode table)",
        ));
    }
    let cols = [
        format!("videos/{key}/chunk_index"),
        format!("videos/{key}/file_index"),
        format!("videos/{key}/from_timestamp"),
    ];
    let mut by_episode = BTreeMap::new();
    for file in &files {
        let mut wanted = vec!["episode_index"];
        wanted.extend(cols.iter().map(|c| c.as_str()));
        let batches = table::read_columns(file, &wanted, &[])?;
        let ep = table::i64_column(&batches, "episode_index", file)?;
        let chunk = table::i64_column(&batches, &cols[0], file)?;
        let fidx = table::i64_column(&batches, &cols[1], file)?;
        let from = table::f32_rows(&batches, &cols[2], 1, file)?;
        for i in 0..ep.len() {
            let rel = format_template(
                template,
                &[
                    ("chunk_index", chunk[i] as usize),
                    ("file_index", fidx[i] as usize),
                ],
            )
            .replace("{video_key}", key);
            by_episode.insert(ep[i], (root.join(rel), from[i] as f64));
        }
    }
    episodes
        .iter()
        .map(|e| {
            let (file, from) = by_episode.get(e).cloned().ok_or_else(|| {
                dataset_err(&dir, format!("has no row for episode {e} (camera `{key}`)"))
            })?;
            Ok((file, video::frame_at(from, info.fps)))
        })
        .collect()
}

/// Frames `[T, h, w, 3]` of camera `key` for the episodes of `ends` / `ids`, each video file
/// decoded once.
fn read_camera(
    root: &Path,
    info: &Info,
    key: &str,
    ends: &[usize],
    ids: &[i64],
) -> Result<ArrayU8> {
    let f = info.feature(root, key)?;
    if f.dtype != "video" {
        return Err(dataset_err(
            &root.join("meta").join("info.json"),
            format!(
                "feature `{key}` has dtype `{}`; maniflow reads cameras stored as videos",
                f.dtype
            ),
        ));
    }
    let [h, w, c] = f.shape[..] else {
        return Err(dataset_err(
            &root.join("meta").join("info.json"),
            format!(
                "feature `{key}` has shape {:?}, expected [height, width, 3]",
                f.shape
            ),
        ));
    };
    if c != 3 {
        return Err(dataset_err(
            &root.join("meta").join("info.json"),
            format!("feature `{key}` has {c} channels; maniflow reads RGB cameras (3)"),
        ));
    }
    let frame = h * w * 3;
    let locations = video_locations(root, info, key, ids)?;
    let mut decoded: BTreeMap<PathBuf, Vec<u8>> = BTreeMap::new();
    let mut data = Vec::with_capacity(ends.last().copied().unwrap_or(0) * frame);
    let mut start = 0;
    for (&end, (file, first)) in ends.iter().zip(&locations) {
        if !decoded.contains_key(file) {
            // Keep one file decoded at a time: episodes of a file are consecutive.
            decoded.clear();
            decoded.insert(file.clone(), video::decode_rgb(file, h, w)?);
        }
        let pixels = &decoded[file];
        let len = end - start;
        let available = pixels.len() / frame;
        if first + len > available {
            return Err(dataset_err(
                file,
                format!(
                    "holds {available} frames; the episode's {len} frames from frame {first} \
                     run past its end (the video is shorter than the parquet data claims)"
                ),
            ));
        }
        data.extend_from_slice(&pixels[first * frame..(first + len) * frame]);
        start = end;
    }
    Ok(ArrayU8 {
        shape: vec![ends.last().copied().unwrap_or(0), h, w, 3],
        data,
    })
}

/// The camera features (`dtype = "video"`) of the LeRobot dataset at `root`.
pub fn camera_keys(root: &Path) -> Result<Vec<String>> {
    Ok(Info::read(root)?
        .features
        .into_iter()
        .filter(|(_, f)| f.dtype == "video")
        .map(|(k, _)| k)
        .collect())
}

impl DatasetSource for LeRobotSource {
    fn name(&self) -> &'static str {
        "lerobot"
    }

    fn recognises(&self, path: &Path) -> bool {
        path.join("meta").join("info.json").is_file()
    }

    /// The numeric features `keys` (every numeric feature when empty), the cameras
    /// `image_keys`, the episodes and their tasks.
    fn read(&self, path: &Path, keys: &[&str], image_keys: &[&str]) -> Result<ReplayBuffer> {
        let info = Info::read(path)?;
        let all: Vec<&str> = info.numeric().map(|(k, _)| k.as_str()).collect();
        let keys: Vec<&str> = if keys.is_empty() { all } else { keys.to_vec() };
        for k in keys.iter().chain(image_keys) {
            info.feature(path, k)?;
        }
        let frames = read_frames(path, &info, &keys)?;
        let (ends, ids) = episode_ends(path, &frames.episode)?;
        let t = frames.episode.len();
        let mut arrays = BTreeMap::new();
        for (k, data) in frames.columns {
            let mut shape = vec![t];
            // A scalar feature (shape [] or [1]) is one channel per frame.
            shape.extend(info.features[&k].shape.iter().copied());
            if shape.len() == 1 {
                shape.push(1);
            }
            arrays.insert(
                k.clone(),
                ArrayF32 {
                    shape,
                    data,
                    stored_dtype: info.features[&k].dtype.clone(),
                },
            );
        }
        let mut images = BTreeMap::new();
        for k in image_keys {
            images.insert(k.to_string(), read_camera(path, &info, k, &ends, &ids)?);
        }
        let task_text = tasks(path, &info)?;
        let instructions = if frames.task.is_empty() || task_text.is_empty() {
            Vec::new()
        } else {
            let mut start = 0;
            let mut out = Vec::new();
            for &end in &ends {
                let ti = frames.task[start];
                out.push(task_text.get(&ti).cloned().ok_or_else(|| {
                    dataset_err(
                        &path.join("meta"),
                        format!("task_index {ti} of frame {start} is not in the task table"),
                    )
                })?);
                start = end;
            }
            out
        };
        Ok(ReplayBuffer {
            path: path.to_path_buf(),
            episode_ends: ends,
            arrays,
            images,
            instructions,
        })
    }

    /// Every numeric feature and the tasks; cameras are named with their codec and size but
    /// not decoded.
    fn describe(&self, path: &Path) -> Result<DatasetSummary> {
        let info = Info::read(path)?;
        let mut summary = DatasetSummary::of_buffer(&self.read(path, &[], &[])?);
        for (k, f) in &info.features {
            if f.dtype == "video" || f.dtype == "image" {
                summary.arrays.push(ArraySummary {
                    key: k.clone(),
                    shape: std::iter::once(summary.frames())
                        .chain(f.shape.iter().copied())
                        .collect(),
                    dtype: format!(
                        "{} (LeRobot {}, not decoded by inspect)",
                        f.dtype, info.codebase_version
                    ),
                    channel_min_max: Vec::new(),
                });
            }
        }
        summary.arrays.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_their_fields() {
        assert_eq!(
            format_template(
                "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                &[("chunk_index", 2), ("file_index", 17)]
            ),
            "data/chunk-002/file-017.parquet"
        );
        assert_eq!(
            format_template(
                "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
                &[("episode_chunk", 0), ("episode_index", 42)]
            ),
            "videos/chunk-000/{video_key}/episode_000042.mp4"
        );
    }

    #[test]
    fn episodes_follow_the_episode_index() {
        let (ends, ids) = episode_ends(Path::new("x"), &[0, 0, 0, 1, 1, 4]).unwrap();
        assert_eq!(ends, vec![3, 5, 6]);
        assert_eq!(ids, vec![0, 1, 4]);
        let e = episode_ends(Path::new("x"), &[0, 1, 0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("episode 0 continues"), "{e}");
    }
}
