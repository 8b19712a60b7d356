//! An RGB raster with lines, filled rectangles and text in a built-in 3x5 pixel font, encoded
//! as PNG.

use std::path::Path;

use crate::error::{Error, Result};

/// An RGB colour.
pub type Rgb = [u8; 3];

/// Width in pixels of one character drawn by [`Canvas::text`] (3 columns and a gap, scaled 2x).
pub const CHAR_W: i64 = 8;
/// Height in pixels of one line of text drawn by [`Canvas::text`].
pub const CHAR_H: i64 = 10;

/// A white RGB image of fixed size that drawing calls clip to.
pub struct Canvas {
    width: usize,
    height: usize,
    px: Vec<Rgb>,
}

impl Canvas {
    /// A white canvas of `width x height` pixels.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            px: vec![[255, 255, 255]; width * height],
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The colour at `(x, y)`, `None` outside the canvas.
    pub fn get(&self, x: i64, y: i64) -> Option<Rgb> {
        self.index(x, y).map(|i| self.px[i])
    }

    fn index(&self, x: i64, y: i64) -> Option<usize> {
        (x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height)
            .then(|| y as usize * self.width + x as usize)
    }

    /// Sets one pixel; outside the canvas nothing happens.
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if let Some(i) = self.index(x, y) {
            self.px[i] = c;
        }
    }

    /// A one-pixel line from `(x0, y0)` to `(x1, y1)` (Bresenham).
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// A filled rectangle with corners `(x0, y0)` and `(x1, y1)` (inclusive, any order).
    pub fn fill(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.set(x, y, c);
            }
        }
    }

    /// Text with its top-left corner at `(x, y)`, [`CHAR_W`] pixels per character. Letters are
    /// drawn as capitals; characters without a glyph are left blank.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb) {
        const SCALE: i64 = 2;
        for (i, ch) in s.chars().enumerate() {
            for (r, bits) in glyph(ch).iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        let (gx, gy) = (x + i as i64 * CHAR_W + col * SCALE, y + r as i64 * SCALE);
                        self.fill((gx, gy), (gx + SCALE - 1, gy + SCALE - 1), c);
                    }
                }
            }
        }
    }

    /// The width in pixels that [`Canvas::text`] gives `s`.
    pub fn text_width(s: &str) -> i64 {
        s.chars().count() as i64 * CHAR_W
    }

    /// The image as PNG bytes.
    pub fn encode_png(&self) -> std::result::Result<Vec<u8>, png::EncodingError> {
        let mut bytes = Vec::new();
        let mut enc = png::Encoder::new(&mut bytes, self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        let data: Vec<u8> = self.px.iter().flatten().copied().collect();
        writer.write_image_data(&data)?;
        writer.finish()?;
        Ok(bytes)
    }

    /// Writes the image as a PNG file, atomically (a reader never sees half a file).
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes = self
            .encode_png()
            .map_err(|e| Error::io(path, std::io::Error::other(e)))?;
        crate::weights::write_atomic(path, &bytes)
    }
}

/// The 3x5 bitmap of a character: five rows, top first, three bits each (left = 4).
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_lowercase() {
        '0' | 'o' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'a' => [2, 5, 7, 5, 5],
        'b' => [6, 5, 6, 5, 6],
        'c' => [7, 4, 4, 4, 7],
        'd' => [6, 5, 5, 5, 6],
        'e' => [7, 4, 7, 4, 7],
        'f' => [7, 4, 6, 4, 4],
        'g' => [3, 4, 5, 5, 3],
        'h' => [5, 5, 7, 5, 5],
        'i' => [7, 2, 2, 2, 7],
        'j' => [1, 1, 1, 5, 2],
        'k' => [5, 5, 6, 5, 5],
        'l' => [4, 4, 4, 4, 7],
        'm' => [5, 7, 7, 5, 5],
        'n' => [6, 5, 5, 5, 5],
        'p' => [7, 5, 7, 4, 4],
        'q' => [2, 5, 5, 6, 3],
        'r' => [6, 5, 6, 5, 5],
        's' => [3, 4, 2, 1, 6],
        't' => [7, 2, 2, 2, 2],
        'u' => [5, 5, 5, 5, 7],
        'v' => [5, 5, 5, 5, 2],
        'w' => [5, 5, 7, 7, 5],
        'x' => [5, 5, 2, 5, 5],
        'y' => [5, 5, 2, 2, 2],
        'z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        ':' => [0, 2, 0, 2, 0],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '_' => [0, 0, 0, 0, 7],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '[' => [3, 2, 2, 2, 3],
        ']' => [6, 2, 2, 2, 6],
        '<' => [1, 2, 4, 2, 1],
        '>' => [4, 2, 1, 2, 4],
        '%' => [5, 1, 2, 4, 5],
        '±' => [2, 7, 2, 0, 7],
        '#' => [5, 7, 5, 7, 5],
        _ => [0; 5],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_letter_and_digit_has_a_distinct_glyph() {
        let chars: Vec<char> = ('a'..='z').chain('1'..='9').collect();
        for &c in &chars {
            assert_ne!(glyph(c), [0; 5], "{c} has no glyph");
        }
        // 'o' and '0' share one; every other pair differs.
        for (i, &a) in chars.iter().enumerate() {
            for &b in &chars[i + 1..] {
                assert_ne!(glyph(a), glyph(b), "{a} and {b} look the same");
            }
        }
    }

    #[test]
    fn drawing_clips_and_png_round_trips() {
        let mut c = Canvas::new(20, 10);
        c.line((-5, 2), (30, 2), [255, 0, 0]);
        c.fill((18, 8), (25, 25), [0, 0, 255]);
        assert_eq!(c.get(0, 2), Some([255, 0, 0]));
        assert_eq!(c.get(19, 2), Some([255, 0, 0]));
        assert_eq!(c.get(19, 9), Some([0, 0, 255]));
        assert_eq!(c.get(0, 0), Some([255, 255, 255]));
        assert_eq!(c.get(20, 0), None);
        let bytes = c.encode_png().unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (20, 10));
        assert_eq!(&buf[(2 * 20) * 3..(2 * 20) * 3 + 3], &[255, 0, 0]);
        assert_eq!(&buf[(9 * 20 + 19) * 3..(9 * 20 + 19) * 3 + 3], &[0, 0, 255]);
    }
}
