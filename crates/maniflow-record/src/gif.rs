//! Animated GIFs from RGB frames, for people without the Rerun viewer.

use std::path::Path;

use crate::{io_err, Result};

/// Writes `frames` (each `[height, width, 3]` RGB bytes, row-major, top row first) as an
/// animated GIF looping forever, `delay_ms` per frame (rounded to 10 ms). The file appears
/// whole ([`maniflow::weights::write_atomic`]).
pub fn write_gif(
    path: &Path,
    frames: &[Vec<u8>],
    width: u16,
    height: u16,
    delay_ms: u32,
) -> Result<()> {
    let want = width as usize * height as usize * 3;
    if let Some(i) = frames.iter().position(|f| f.len() != want) {
        return Err(io_err(
            path,
            format!(
                "frame {i} holds {} bytes; a {width} x {height} RGB frame holds {want}",
                frames[i].len()
            ),
        ));
    }
    let mut bytes = Vec::new();
    {
        let mut encoder =
            gif::Encoder::new(&mut bytes, width, height, &[]).map_err(|e| io_err(path, e))?;
        encoder
            .set_repeat(gif::Repeat::Infinite)
            .map_err(|e| io_err(path, e))?;
        for px in frames {
            let mut frame = gif::Frame::from_rgb_speed(width, height, px, 10);
            frame.delay = (delay_ms / 10).min(u16::MAX as u32) as u16;
            encoder.write_frame(&frame).map_err(|e| io_err(path, e))?;
        }
    }
    maniflow::weights::write_atomic(path, &bytes).map_err(|e| io_err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_through_the_decoder() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.gif");
        let red: Vec<u8> = [255, 0, 0].repeat(4 * 3);
        let blue: Vec<u8> = [0, 0, 255].repeat(4 * 3);
        write_gif(&path, &[red, blue], 4, 3, 100).unwrap();
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut d = opts.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        let mut firsts = Vec::new();
        while let Some(f) = d.read_next_frame().unwrap() {
            assert_eq!((f.width, f.height, f.delay), (4, 3, 10));
            firsts.push(f.buffer[..3].to_vec());
        }
        assert_eq!(firsts, vec![vec![255, 0, 0], vec![0, 0, 255]]);
        // A frame of the wrong size is refused, naming the file, and nothing is written.
        let bad = dir.path().join("b.gif");
        let e = write_gif(&bad, &[vec![0; 5]], 4, 3, 100)
            .unwrap_err()
            .to_string();
        assert!(e.contains("b.gif") && e.contains("36"), "{e}");
        assert!(!bad.exists());
    }
}
