//! Writing LeRobot v3.0 datasets: the frames as one parquet file (LeRobot's column types and
//! the Hugging Face feature metadata it reads them with), the episode and task tables, every
//! camera as one AV1 MP4 (the episodes one after the other, as LeRobot 0.4 writes them, encoded
//! by the ffmpeg program), and `meta/info.json`. A dataset is written under a temporary name and
//! renamed when complete, so a failure leaves nothing half written.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, ListArray, RecordBatch, StringArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};

use crate::data::replay_buffer::{dataset_err, ReplayBuffer};
use crate::error::Result;

/// One feature of the dataset to write: the buffer's array `key` under the LeRobot name `name`,
/// with the `info` LeRobot keeps beside its shape (e.g. a depth map's unit and camera).
#[derive(Debug, Clone)]
pub struct LeRobotFeature {
    /// The replay buffer's array (or image array).
    pub key: String,
    /// The LeRobot feature name, e.g. `observation.state`.
    pub name: String,
    /// Extra `info` of the feature in `meta/info.json` (none: no `info`).
    pub info: Option<Value>,
}

/// The LeRobot name maniflow gives a DP3 / maniflow zarr array: `action` stays, `state` and
/// `agent_pos` become `observation.state`, camera images `observation.images.<key>`, anything
/// else `observation.<key>`.
pub fn lerobot_name(key: &str, is_image: bool) -> String {
    match key {
        "action" => "action".into(),
        "state" | "agent_pos" => "observation.state".into(),
        k if is_image => format!("observation.images.{k}"),
        k => format!("observation.{k}"),
    }
}

/// A float column of `rows` rows of `shape` (flattened values): a float per row, a fixed-size
/// list per row (`[d]`), or lists of fixed-size lists (`[n, d]`, LeRobot's `Array2D`).
fn float_column(values: &[f32], rows: usize, shape: &[usize]) -> Result<(ArrayRef, Field)> {
    let leaf = Arc::new(Float32Array::from(values.to_vec())) as ArrayRef;
    let err = |e: arrow_schema::ArrowError| dataset_err(Path::new("."), format!("arrow: {e}"));
    Ok(match shape {
        [] | [1] => (leaf, Field::new("x", DataType::Float32, false)),
        [d] => {
            let item = Arc::new(Field::new("element", DataType::Float32, true));
            let a =
                FixedSizeListArray::try_new(item.clone(), *d as i32, leaf, None).map_err(err)?;
            let dt = DataType::FixedSizeList(item, *d as i32);
            (Arc::new(a) as ArrayRef, Field::new("x", dt, true))
        }
        [n, d] => {
            let item = Arc::new(Field::new("element", DataType::Float32, true));
            let inner = ListArray::try_new(
                item.clone(),
                OffsetBuffer::from_lengths(std::iter::repeat_n(*d, rows * n)),
                leaf,
                None,
            )
            .map_err(err)?;
            let inner_field = Arc::new(Field::new("element", DataType::List(item), true));
            let outer = ListArray::try_new(
                inner_field.clone(),
                OffsetBuffer::from_lengths(std::iter::repeat_n(*n, rows)),
                Arc::new(inner),
                None,
            )
            .map_err(err)?;
            let field =
                Field::new("x", DataType::List(inner_field), true).with_metadata(HashMap::from([
                    (
                        "ARROW:extension:name".to_string(),
                        "datasets.features.features.Array2DExtensionType".to_string(),
                    ),
                    (
                        "ARROW:extension:metadata".to_string(),
                        format!("[[{n}, {d}], \"float32\"]"),
                    ),
                ]));
            (Arc::new(outer) as ArrayRef, field)
        }
        s => {
            return Err(dataset_err(
                Path::new("."),
                format!("a feature of shape {s:?}: LeRobot writing takes up to 2 dimensions"),
            ))
        }
    })
}

/// The Hugging Face `datasets` feature of a float column of `shape`.
fn hf_feature(shape: &[usize]) -> Value {
    match shape {
        [] | [1] => json!({"dtype": "float32", "_type": "Value"}),
        [d] => {
            json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": d, "_type": "List"})
        }
        s => json!({"shape": s, "dtype": "float32", "_type": "Array2D"}),
    }
}

/// Writes one parquet file of `columns` (with schema metadata `metadata`).
fn write_parquet(
    path: &Path,
    columns: Vec<(String, ArrayRef, Field)>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, _, f)| f.clone().with_name(name))
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    let batch = RecordBatch::try_new(schema.clone(), columns.into_iter().map(|c| c.1).collect())
        .map_err(|e| dataset_err(path, format!("arrow: {e}")))?;
    std::fs::create_dir_all(path.parent().unwrap())
        .map_err(|e| crate::error::Error::io(path, e))?;
    let file = File::create(path).map_err(|e| crate::error::Error::io(path, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w = ArrowWriter::try_new(file, schema, Some(props))
        .map_err(|e| dataset_err(path, format!("parquet: {e}")))?;
    w.write(&batch)
        .and_then(|_| w.close().map(|_| ()))
        .map_err(|e| dataset_err(path, format!("parquet: {e}")))
}

fn i64_col(name: &str, v: Vec<i64>) -> (String, ArrayRef, Field) {
    (
        name.into(),
        Arc::new(Int64Array::from(v)),
        Field::new(name, DataType::Int64, false),
    )
}

/// Encodes `frames` `[T, h, w, 3]` as an AV1 (yuv420p) MP4 at `fps`, as LeRobot 0.4 does
/// (`libsvtav1`, GOP 2, CRF 30), with the ffmpeg program.
fn encode_video(path: &Path, frames: &[u8], h: usize, w: usize, fps: f64) -> Result<()> {
    std::fs::create_dir_all(path.parent().unwrap())
        .map_err(|e| crate::error::Error::io(path, e))?;
    let ffmpeg = std::env::var("MANIFLOW_FFMPEG").unwrap_or_else(|_| "ffmpeg".into());
    let mut child = Command::new(&ffmpeg)
        .args(["-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s"])
        .arg(format!("{w}x{h}"))
        .arg("-r")
        .arg(format!("{fps}"))
        .args(["-i", "-", "-c:v", "libsvtav1", "-pix_fmt", "yuv420p", "-g", "2", "-crf", "30"])
        .arg(path)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            dataset_err(
                path,
                format!("encoding the video needs the `{ffmpeg}` program ({e}); scripts/setup_python.sh installs it"),
            )
        })?;
    let written = child.stdin.take().unwrap().write_all(frames);
    let out = child
        .wait_with_output()
        .map_err(|e| dataset_err(path, format!("ffmpeg: {e}")))?;
    if written.is_err() || !out.status.success() {
        return Err(dataset_err(
            path,
            format!(
                "ffmpeg could not encode it: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    Ok(())
}

/// Writes `buf` (its arrays and camera images named by `features`) at `out` as a LeRobot v3.0
/// dataset recorded at `fps` frames per second, with each episode's instruction (or
/// `default_task`) as its task. Episodes go into data and video files of whole episodes; a new
/// file starts once one holds `frames_per_file` frames (default: about LeRobot's 100 MB of
/// parquet data). `out` must not exist.
pub fn write_lerobot(
    out: &Path,
    buf: &ReplayBuffer,
    features: &[LeRobotFeature],
    fps: f64,
    default_task: &str,
    frames_per_file: Option<usize>,
) -> Result<()> {
    if out.exists() {
        return Err(dataset_err(out, "already exists; refusing to overwrite"));
    }
    if !(fps.is_finite() && fps > 0.0) {
        return Err(dataset_err(out, format!("fps {fps} must be > 0")));
    }
    let parent = out.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| crate::error::Error::io(parent, e))?;
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        out.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("lerobot"),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = write_into(&tmp, buf, features, fps, default_task, frames_per_file);
    match result {
        Ok(()) => std::fs::rename(&tmp, out).map_err(|e| crate::error::Error::io(out, e)),
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

fn write_into(
    root: &Path,
    buf: &ReplayBuffer,
    features: &[LeRobotFeature],
    fps: f64,
    default_task: &str,
    frames_per_file: Option<usize>,
) -> Result<()> {
    let t = buf.episode_ends.last().copied().unwrap_or(0);
    let n_ep = buf.n_episodes();
    if t == 0 {
        return Err(dataset_err(&buf.path, "has no frames to write"));
    }
    // Episode of every frame, and each episode's task.
    let mut episode = Vec::with_capacity(t);
    let mut frame_index = Vec::with_capacity(t);
    for e in 0..n_ep {
        for (k, _) in buf.episode_range(e).enumerate() {
            episode.push(e as i64);
            frame_index.push(k as i64);
        }
    }
    let episode_task: Vec<String> = (0..n_ep)
        .map(|e| {
            buf.instructions
                .get(e)
                .cloned()
                .unwrap_or_else(|| default_task.to_string())
        })
        .collect();
    let mut tasks: Vec<String> = Vec::new();
    for task in &episode_task {
        if !tasks.contains(task) {
            tasks.push(task.clone());
        }
    }
    let task_index: Vec<i64> = episode
        .iter()
        .map(|&e| {
            tasks
                .iter()
                .position(|x| *x == episode_task[e as usize])
                .unwrap() as i64
        })
        .collect();

    // Episodes into files of whole episodes.
    let bytes_per_frame: usize = 40
        + features
            .iter()
            .filter_map(|f| buf.arrays.get(&f.key))
            .map(|a| 4 * a.shape[1..].iter().product::<usize>())
            .sum::<usize>();
    let per_file = frames_per_file
        .unwrap_or((100 << 20) / bytes_per_frame)
        .max(1);
    let mut file_of_episode = Vec::with_capacity(n_ep);
    let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
    for e in 0..n_ep {
        match groups.last_mut() {
            Some(g) if buf.episode_range(g.start).start + per_file > buf.episode_range(e).start => {
                g.end = e + 1
            }
            _ => groups.push(e..e + 1),
        }
        file_of_episode.push(groups.len() - 1);
    }

    let mut info_features = serde_json::Map::new();
    let mut hf = serde_json::Map::new();
    for f in features {
        if let Some(img) = buf.images.get(&f.key) {
            let (h, w) = (img.shape[1], img.shape[2]);
            let mut entry = json!({
                "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": "av1",
                         "video.pix_fmt": "yuv420p", "video.is_depth_map": false,
                         "video.fps": fps, "video.channels": 3, "has_audio": false},
            });
            if let Some(extra) = &f.info {
                merge(&mut entry["info"], extra);
            }
            info_features.insert(f.name.clone(), entry);
            continue;
        }
        let arr = buf.get(&f.key)?;
        let shape: Vec<usize> = arr.shape[1..].to_vec();
        hf.insert(f.name.clone(), hf_feature(&shape));
        let mut entry = json!({"dtype": "float32", "shape": shape, "names": null});
        if let Some(extra) = &f.info {
            entry["info"] = extra.clone();
        }
        info_features.insert(f.name.clone(), entry);
    }
    for (name, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        hf.insert(name.into(), json!({"dtype": dtype, "_type": "Value"}));
        info_features.insert(
            name.into(),
            json!({"dtype": dtype, "shape": [1], "names": null}),
        );
    }
    let hf_meta = json!({"info": {"features": hf}}).to_string();
    let videos: Vec<(&String, &crate::data::ArrayU8)> = features
        .iter()
        .filter_map(|f| buf.images.get(&f.key).map(|img| (&f.name, img)))
        .collect();
    // The first frame of each file, for the videos' timestamps.
    let mut file_start = Vec::new();
    for (fi, g) in groups.iter().enumerate() {
        let rows = buf.episode_range(g.start).start..buf.episode_range(g.end - 1).end;
        file_start.push(rows.start);
        let n = rows.len();
        let mut columns = Vec::new();
        for f in features.iter().filter(|f| !buf.images.contains_key(&f.key)) {
            let arr = buf.get(&f.key)?;
            let width: usize = arr.shape[1..].iter().product();
            let (col, field) = float_column(
                &arr.data[rows.start * width..rows.end * width],
                n,
                &arr.shape[1..],
            )?;
            columns.push((f.name.clone(), col, field));
        }
        let timestamps: Vec<f32> = frame_index[rows.clone()]
            .iter()
            .map(|&k| (k as f64 / fps) as f32)
            .collect();
        columns.push((
            "timestamp".into(),
            Arc::new(Float32Array::from(timestamps)),
            Field::new("timestamp", DataType::Float32, false),
        ));
        columns.push(i64_col("frame_index", frame_index[rows.clone()].to_vec()));
        columns.push(i64_col("episode_index", episode[rows.clone()].to_vec()));
        columns.push(i64_col(
            "index",
            (rows.start as i64..rows.end as i64).collect(),
        ));
        columns.push(i64_col("task_index", task_index[rows.clone()].to_vec()));
        write_parquet(
            &root.join(format!("data/chunk-000/file-{fi:03}.parquet")),
            columns,
            HashMap::from([("huggingface".to_string(), hf_meta.clone())]),
        )?;
        // Cameras: one file each per group, its episodes one after the other.
        for (name, img) in &videos {
            let (h, w) = (img.shape[1], img.shape[2]);
            let frame = h * w * 3;
            encode_video(
                &root.join(format!("videos/{name}/chunk-000/file-{fi:03}.mp4")),
                &img.data[rows.start * frame..rows.end * frame],
                h,
                w,
                fps,
            )?;
        }
    }

    // The episode table.
    let mut ep_cols: Vec<(String, ArrayRef, Field)> =
        vec![i64_col("episode_index", (0..n_ep as i64).collect())];
    let task_lists = ListArray::try_new(
        Arc::new(Field::new("element", DataType::Utf8, true)),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, n_ep)),
        Arc::new(StringArray::from(episode_task.clone())),
        None,
    )
    .map_err(|e| dataset_err(root, format!("arrow: {e}")))?;
    ep_cols.push((
        "tasks".into(),
        Arc::new(task_lists),
        Field::new(
            "tasks",
            DataType::List(Arc::new(Field::new("element", DataType::Utf8, true))),
            true,
        ),
    ));
    let lens: Vec<i64> = (0..n_ep)
        .map(|e| buf.episode_range(e).len() as i64)
        .collect();
    let from: Vec<i64> = (0..n_ep)
        .map(|e| buf.episode_range(e).start as i64)
        .collect();
    let to: Vec<i64> = (0..n_ep).map(|e| buf.episode_range(e).end as i64).collect();
    ep_cols.push(i64_col("length", lens));
    let file_index: Vec<i64> = file_of_episode.iter().map(|&f| f as i64).collect();
    ep_cols.push(i64_col("data/chunk_index", vec![0; n_ep]));
    ep_cols.push(i64_col("data/file_index", file_index.clone()));
    ep_cols.push(i64_col("dataset_from_index", from.clone()));
    ep_cols.push(i64_col("dataset_to_index", to.clone()));
    for (name, _) in &videos {
        ep_cols.push(i64_col(
            &format!("videos/{name}/chunk_index"),
            vec![0; n_ep],
        ));
        ep_cols.push(i64_col(
            &format!("videos/{name}/file_index"),
            file_index.clone(),
        ));
        for (col, idx) in [("from_timestamp", &from), ("to_timestamp", &to)] {
            let v: Vec<f64> = idx
                .iter()
                .zip(&file_of_episode)
                .map(|(&i, &f)| (i as usize - file_start[f]) as f64 / fps)
                .collect();
            let key = format!("videos/{name}/{col}");
            ep_cols.push((
                key.clone(),
                Arc::new(arrow_array::Float64Array::from(v)),
                Field::new(&key, DataType::Float64, false),
            ));
        }
    }
    ep_cols.push(i64_col("meta/episodes/chunk_index", vec![0; n_ep]));
    ep_cols.push(i64_col("meta/episodes/file_index", vec![0; n_ep]));
    write_parquet(
        &root.join("meta/episodes/chunk-000/file-000.parquet"),
        ep_cols,
        HashMap::new(),
    )?;

    // The task table, indexed by the task text as pandas writes it.
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}],
        "attributes": {}, "creator": {"library": "maniflow", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0",
    });
    write_parquet(
        &root.join("meta/tasks.parquet"),
        vec![
            i64_col("task_index", (0..tasks.len() as i64).collect()),
            (
                "__index_level_0__".into(),
                Arc::new(StringArray::from(tasks.clone())),
                Field::new("__index_level_0__", DataType::Utf8, false),
            ),
        ],
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    )?;

    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": null,
        "total_episodes": n_ep,
        "total_frames": t,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": format!("0:{n_ep}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": if videos.is_empty() { Value::Null } else {
            json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4") },
        "features": info_features,
    });
    let path = root.join("meta/info.json");
    std::fs::write(&path, serde_json::to_string_pretty(&info).unwrap())
        .map_err(|e| crate::error::Error::io(&path, e))?;
    Ok(())
}

/// Adds the fields of `extra` (an object) to `into`.
fn merge(into: &mut Value, extra: &Value) {
    if let (Some(a), Some(b)) = (into.as_object_mut(), extra.as_object()) {
        for (k, v) in b {
            a.insert(k.clone(), v.clone());
        }
    }
}

/// The features of a whole replay buffer with maniflow's LeRobot names ([`lerobot_name`]).
pub fn all_features(buf: &ReplayBuffer) -> Vec<LeRobotFeature> {
    let arrays = buf.arrays.keys().map(|k| (k, false));
    let images = buf.images.keys().map(|k| (k, true));
    let by_name: BTreeMap<String, LeRobotFeature> = arrays
        .chain(images)
        .map(|(key, is_image)| {
            let name = lerobot_name(key, is_image);
            let feature = LeRobotFeature {
                key: key.clone(),
                name: name.clone(),
                info: None,
            };
            (name, feature)
        })
        .collect();
    by_name.into_values().collect()
}
