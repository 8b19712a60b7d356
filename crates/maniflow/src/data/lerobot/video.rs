//! Camera streams of LeRobot datasets: MP4 files (AV1 by LeRobot 0.4's default, H.264 from
//! older writers) decoded to RGB frames by the `ffmpeg` program (Debian's, which
//! `scripts/setup_python.sh` installs; `MANIFLOW_FFMPEG` names another). Each file is decoded
//! once, whole, into `[frames, height, width, 3]` uint8; episodes are slices of it by their
//! timestamps.

use std::path::Path;
use std::process::{Command, Stdio};

use crate::data::replay_buffer::dataset_err;
use crate::error::Result;

/// The ffmpeg program to run.
fn ffmpeg() -> String {
    std::env::var("MANIFLOW_FFMPEG").unwrap_or_else(|_| "ffmpeg".to_string())
}

/// Decodes every frame of the video `file` as RGB `[frames, height, width, 3]` (row-major,
/// top row first); frames of another size than `height x width` are an error, as is a file
/// ffmpeg cannot decode (an unsupported codec), with ffmpeg's own message.
pub(super) fn decode_rgb(file: &Path, height: usize, width: usize) -> Result<Vec<u8>> {
    if !file.is_file() {
        return Err(dataset_err(
            file,
            "the video file is missing (info.json's `video_path` template points here)",
        ));
    }
    let out = Command::new(ffmpeg())
        .args(["-v", "error", "-nostdin", "-i"])
        .arg(file)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| {
            dataset_err(
                file,
                format!(
                    "decoding the video needs the `{}` program ({e}); scripts/setup_python.sh \
                     installs Debian's ffmpeg, or set MANIFLOW_FFMPEG",
                    ffmpeg()
                ),
            )
        })?;
    if !out.status.success() {
        return Err(dataset_err(
            file,
            format!(
                "ffmpeg cannot decode it: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let frame = height * width * 3;
    if out.stdout.is_empty() || out.stdout.len() % frame != 0 {
        return Err(dataset_err(
            file,
            format!(
                "decoded {} bytes, not whole {height} x {width} RGB frames (info.json's shape \
                 for this camera)",
                out.stdout.len()
            ),
        ));
    }
    Ok(out.stdout)
}

/// The frame of `timestamp` seconds in a stream of `fps` frames per second.
pub(super) fn frame_at(timestamp: f64, fps: f64) -> usize {
    (timestamp * fps).round().max(0.0) as usize
}
