//! `metrics.jsonl`: one JSON object per logged step (step, epoch, loss, one `loss_<part>` per
//! loss part the objective names, e.g. `loss_flow` and `loss_ct` for ManiFlow, lr, time), one per validation (step, epoch, val_loss, time) and one per closed-loop evaluation
//! (step, epoch, success_rate, eval_steps, time), appended as training runs.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct MetricsLine {
    /// Optimiser steps taken so far.
    pub step: usize,
    /// Epoch (0-based) of the step.
    pub epoch: usize,
    /// Total training loss.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// The objective's loss parts by metric name (`loss_<part>`, e.g. `loss_flow`, `loss_ct`).
    #[serde(flatten)]
    pub parts: BTreeMap<String, f64>,
    /// Learning rate of the step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// Gradient norm before clipping.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<f64>,
    /// Validation loss (validation lines only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val_loss: Option<f64>,
    /// Closed-loop success rate (evaluation lines only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_rate: Option<f64>,
    /// Euler steps per policy call of that evaluation (evaluation lines only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_steps: Option<usize>,
    /// Seconds of training so far.
    pub time: f64,
}

/// The metrics columns of an objective's loss parts: `(flow, 0.1)` becomes `loss_flow: 0.1`.
pub fn loss_parts(parts: &[(&str, f64)]) -> BTreeMap<String, f64> {
    parts
        .iter()
        .map(|(name, v)| (format!("loss_{name}"), *v))
        .collect()
}

/// Appends metrics lines to a file.
pub struct MetricsWriter {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsWriter {
    /// Opens `path` for appending, first dropping lines after `keep_up_to_step` (used on resume,
    /// so the file continues exactly where the checkpoint left off).
    pub fn open(path: &Path, keep_up_to_step: Option<usize>) -> Result<Self> {
        if let (Some(limit), true) = (keep_up_to_step, path.is_file()) {
            let kept: Vec<String> = read(path)?
                .into_iter()
                .filter(|l| l.step <= limit)
                .map(|l| serde_json::to_string(&l).unwrap())
                .collect();
            let mut text = kept.join("\n");
            if !text.is_empty() {
                text.push('\n');
            }
            crate::weights::write_atomic(path, text.as_bytes())?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one line.
    pub fn write(&mut self, line: &MetricsLine) -> Result<()> {
        let text = serde_json::to_string(line).expect("metrics json");
        writeln!(self.file, "{text}").map_err(|e| Error::io(&self.path, e))
    }
}

/// Largest metrics file read (a paper-scale run writes about 100 MB).
const MAX_METRICS_BYTES: u64 = 4 << 30;

/// Reads every line of a metrics file. A last line cut short (no newline, not JSON: the process
/// was killed while writing it) is dropped; any other line that is not a metrics record is an
/// error naming the file and the line.
pub fn read(path: &Path) -> Result<Vec<MetricsLine>> {
    let text = crate::weights::read_text_bounded(path, MAX_METRICS_BYTES)?;
    let torn_tail = !text.is_empty() && !text.ends_with('\n');
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, l) in lines.iter().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(l) {
            Ok(line) => out.push(line),
            Err(_) if torn_tail && i + 1 == lines.len() => {}
            Err(e) => {
                return Err(Error::Metrics {
                    path: path.to_path_buf(),
                    reason: format!("line {}: not a metrics record ({e})", i + 1),
                })
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 7: metrics carry whatever loss parts the objective names, and lines written before
    /// the objective registry (fixed `loss_flow` / `loss_ct` fields) read back the same.
    #[test]
    fn loss_parts_are_named_columns_and_old_lines_still_parse() {
        let line = MetricsLine {
            step: 3,
            parts: loss_parts(&[("mse", 0.25)]),
            ..Default::default()
        };
        let text = serde_json::to_string(&line).unwrap();
        assert!(text.contains("\"loss_mse\":0.25"), "{text}");
        assert_eq!(serde_json::from_str::<MetricsLine>(&text).unwrap(), line);
        let old: MetricsLine = serde_json::from_str(
            r#"{"step":1,"epoch":0,"loss":2.0,"loss_flow":1.5,"loss_ct":0.5,"lr":0.0,"time":0.1}"#,
        )
        .unwrap();
        assert_eq!(old.parts.get("loss_flow"), Some(&1.5));
        assert_eq!(old.parts.get("loss_ct"), Some(&0.5));
        assert_eq!(old.loss, Some(2.0));
    }

    /// Issue 32: a kill while a line was written left it cut short, and `--resume` then
    /// refused the file (calling it a "tensor file"). The torn last line is dropped; a bad line
    /// elsewhere is still refused, naming the metrics file and the line.
    #[test]
    fn a_torn_last_line_is_dropped_and_other_bad_lines_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let line = |step: usize| {
            serde_json::to_string(&MetricsLine {
                step,
                ..Default::default()
            })
            .unwrap()
        };
        let torn = format!("{}\n{}\n{}", line(1), line(2), &line(3)[..9]);
        std::fs::write(&path, &torn).unwrap();
        let steps: Vec<usize> = read(&path).unwrap().iter().map(|l| l.step).collect();
        assert_eq!(steps, vec![1, 2]);
        // Resuming at step 2 rewrites the file whole, then appends.
        let mut w = MetricsWriter::open(&path, Some(2)).unwrap();
        w.write(&MetricsLine {
            step: 3,
            ..Default::default()
        })
        .unwrap();
        let steps: Vec<usize> = read(&path).unwrap().iter().map(|l| l.step).collect();
        assert_eq!(steps, vec![1, 2, 3]);
        std::fs::write(&path, format!("{}\nnot json\n{}\n", line(1), line(2))).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(
            e.starts_with("metrics file") && e.contains("metrics.jsonl") && e.contains("line 2"),
            "{e}"
        );
    }
}
