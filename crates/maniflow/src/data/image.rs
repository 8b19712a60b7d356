//! Camera images: from stored `[h, w, 3]` pixels (0-255) to the encoder's channel-first values
//! in [0, 1], with the authors' training augmentation (`maniflow_image_timm_policy.yaml`): a
//! random crop of `crop_ratio` of the side resized back, a random rotation, colour jitter
//! (brightness, contrast, saturation, hue, in a random order as torchvision's `ColorJitter`).
//! At inference the crop is the centre one and nothing is random (the authors' encoder applies
//! its random transforms at evaluation too; we do not).
//!
//! Runs on the CPU loader thread; images stay `u8` in memory until a batch is built.

use rand::seq::SliceRandom;
use rand::Rng;

use crate::nn::image_encoder::ImageEncoderConfig;

/// A channel-first float image `[3, h, w]`.
struct Chw {
    h: usize,
    w: usize,
    v: Vec<f32>,
}

impl Chw {
    fn from_hwc<T: Copy + Into<f32>>(px: &[T], h: usize, w: usize) -> Self {
        let mut v = vec![0f32; 3 * h * w];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    v[c * h * w + y * w + x] = px[(y * w + x) * 3 + c].into() / 255.0;
                }
            }
        }
        Self { h, w, v }
    }

    fn at(&self, c: usize, y: usize, x: usize) -> f32 {
        self.v[c * self.h * self.w + y * self.w + x]
    }

    /// The `ch x cw` window at (`top`, `left`), resized to `oh x ow` bilinearly (half-pixel
    /// centres, as `F.interpolate(align_corners=False)`).
    fn crop_resize(
        &self,
        top: usize,
        left: usize,
        ch: usize,
        cw: usize,
        oh: usize,
        ow: usize,
    ) -> Self {
        let mut v = vec![0f32; 3 * oh * ow];
        let (sy, sx) = (ch as f32 / oh as f32, cw as f32 / ow as f32);
        for y in 0..oh {
            let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (ch - 1) as f32);
            let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
            let y1 = (y0 + 1).min(ch - 1);
            for x in 0..ow {
                let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (cw - 1) as f32);
                let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
                let x1 = (x0 + 1).min(cw - 1);
                for c in 0..3 {
                    let p = |yy: usize, xx: usize| self.at(c, top + yy, left + xx);
                    let top_row = p(y0, x0) * (1.0 - tx) + p(y0, x1) * tx;
                    let bottom = p(y1, x0) * (1.0 - tx) + p(y1, x1) * tx;
                    v[c * oh * ow + y * ow + x] = top_row * (1.0 - ty) + bottom * ty;
                }
            }
        }
        Self { h: oh, w: ow, v }
    }

    /// Rotation by `deg` degrees about the centre, nearest neighbour, zero fill (torchvision's
    /// `RandomRotation` defaults).
    fn rotate(&self, deg: f32) -> Self {
        let (s, c) = deg.to_radians().sin_cos();
        let (cy, cx) = ((self.h as f32 - 1.0) / 2.0, (self.w as f32 - 1.0) / 2.0);
        let mut v = vec![0f32; self.v.len()];
        for y in 0..self.h {
            for x in 0..self.w {
                let (dy, dx) = (y as f32 - cy, x as f32 - cx);
                // Inverse map: where the output pixel comes from.
                let sx = (c * dx - s * dy + cx).round();
                let sy = (s * dx + c * dy + cy).round();
                if sx >= 0.0 && sy >= 0.0 && (sx as usize) < self.w && (sy as usize) < self.h {
                    for ch in 0..3 {
                        v[ch * self.h * self.w + y * self.w + x] =
                            self.at(ch, sy as usize, sx as usize);
                    }
                }
            }
        }
        Self {
            h: self.h,
            w: self.w,
            v,
        }
    }

    fn gray(&self, i: usize) -> f32 {
        let n = self.h * self.w;
        0.299 * self.v[i] + 0.587 * self.v[n + i] + 0.114 * self.v[2 * n + i]
    }

    fn brightness(&mut self, f: f32) {
        self.v
            .iter_mut()
            .for_each(|x| *x = (*x * f).clamp(0.0, 1.0));
    }

    fn contrast(&mut self, f: f32) {
        let n = self.h * self.w;
        let mean = (0..n).map(|i| self.gray(i)).sum::<f32>() / n as f32;
        self.v
            .iter_mut()
            .for_each(|x| *x = (f * *x + (1.0 - f) * mean).clamp(0.0, 1.0));
    }

    fn saturation(&mut self, f: f32) {
        let n = self.h * self.w;
        for i in 0..n {
            let g = self.gray(i);
            for c in 0..3 {
                let x = &mut self.v[c * n + i];
                *x = (f * *x + (1.0 - f) * g).clamp(0.0, 1.0);
            }
        }
    }

    fn hue(&mut self, shift: f32) {
        let n = self.h * self.w;
        for i in 0..n {
            let (r, g, b) = (self.v[i], self.v[n + i], self.v[2 * n + i]);
            let (h, s, v) = rgb_to_hsv(r, g, b);
            let (r, g, b) = hsv_to_rgb((h + shift).rem_euclid(1.0), s, v);
            self.v[i] = r;
            self.v[n + i] = g;
            self.v[2 * n + i] = b;
        }
    }
}

fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let h = if d <= 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    let s = if max <= 0.0 { 0.0 } else { d / max };
    (h, s, max)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = h * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match (i as i32).rem_euclid(6) {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

/// Side of the crop: `floor(side * ratio)` as the authors' `RandomCrop(int(84 * 0.95))`.
fn crop_side(side: usize, ratio: f64) -> usize {
    ((side as f64 * ratio) as usize).clamp(1, side)
}

/// Inference preprocessing of one `[h, w, 3]` image (values 0-255): the centre crop of
/// `crop_ratio`, resized back to `h x w`; returns `[3, h, w]` values in [0, 1].
pub fn preprocess_image<T: Copy + Into<f32>>(
    pixels: &[T],
    h: usize,
    w: usize,
    cfg: &ImageEncoderConfig,
) -> Vec<f32> {
    let img = Chw::from_hwc(pixels, h, w);
    let (ch, cw) = (crop_side(h, cfg.crop_ratio), crop_side(w, cfg.crop_ratio));
    if ch == h && cw == w {
        return img.v;
    }
    img.crop_resize((h - ch) / 2, (w - cw) / 2, ch, cw, h, w).v
}

/// Training preprocessing of one `[h, w, 3]` image (values 0-255): random crop + resize,
/// random rotation, colour jitter in a random order; returns `[3, h, w]` values in [0, 1].
pub fn augment_image<R: Rng>(
    pixels: &[u8],
    h: usize,
    w: usize,
    cfg: &ImageEncoderConfig,
    rng: &mut R,
) -> Vec<f32> {
    let img = Chw::from_hwc(pixels, h, w);
    let (ch, cw) = (crop_side(h, cfg.crop_ratio), crop_side(w, cfg.crop_ratio));
    let top = rng.random_range(0..=h - ch);
    let left = rng.random_range(0..=w - cw);
    let mut img = img.crop_resize(top, left, ch, cw, h, w);
    if cfg.rotation_degrees > 0.0 {
        let d = cfg.rotation_degrees as f32;
        img = img.rotate(rng.random_range(-d..=d));
    }
    let factor = |rng: &mut R, amount: f64| {
        let a = amount as f32;
        rng.random_range((1.0 - a).max(0.0)..=1.0 + a)
    };
    let mut order = [0usize, 1, 2, 3];
    order.shuffle(rng);
    for op in order {
        match op {
            0 if cfg.brightness > 0.0 => {
                let f = factor(rng, cfg.brightness);
                img.brightness(f)
            }
            1 if cfg.contrast > 0.0 => {
                let f = factor(rng, cfg.contrast);
                img.contrast(f)
            }
            2 if cfg.saturation > 0.0 => {
                let f = factor(rng, cfg.saturation);
                img.saturation(f)
            }
            3 if cfg.hue > 0.0 => {
                let hmax = cfg.hue as f32;
                img.hue(rng.random_range(-hmax..=hmax))
            }
            _ => {}
        }
    }
    img.v
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn ramp(h: usize, w: usize) -> Vec<u8> {
        (0..h * w * 3).map(|i| (i * 7 % 256) as u8).collect()
    }

    #[test]
    fn inference_preprocessing_is_channel_first_unit_range_and_crops_the_centre() {
        let cfg = ImageEncoderConfig {
            crop_ratio: 1.0,
            ..ImageEncoderConfig::default()
        };
        let px = ramp(4, 5);
        let out = preprocess_image(&px, 4, 5, &cfg);
        // Channel 1 of pixel (2, 3) is stored at HWC index (2*5+3)*3+1.
        assert_eq!(out[20 + 2 * 5 + 3], px[(2 * 5 + 3) * 3 + 1] as f32 / 255.0);
        // A uniform image stays uniform under any crop and resize.
        let flat = vec![200u8; 84 * 84 * 3];
        let v = preprocess_image(&flat, 84, 84, &ImageEncoderConfig::default());
        assert_eq!(v.len(), 3 * 84 * 84);
        assert!(v.iter().all(|x| (x - 200.0 / 255.0).abs() < 1e-6));
    }

    #[test]
    fn hsv_round_trip_and_identity_jitter() {
        for (r, g, b) in [
            (0.2f32, 0.5, 0.9),
            (1.0, 0.0, 0.0),
            (0.3, 0.3, 0.3),
            (0.9, 0.8, 0.1),
        ] {
            let (h, s, v) = rgb_to_hsv(r, g, b);
            let (r2, g2, b2) = hsv_to_rgb(h, s, v);
            assert!((r - r2).abs() < 1e-5 && (g - g2).abs() < 1e-5 && (b - b2).abs() < 1e-5);
        }
        // Zero jitter, no rotation, full crop: augmentation equals inference preprocessing.
        let cfg = ImageEncoderConfig {
            crop_ratio: 1.0,
            rotation_degrees: 0.0,
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
            hue: 0.0,
            ..ImageEncoderConfig::default()
        };
        let px = ramp(6, 6);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        assert_eq!(
            augment_image(&px, 6, 6, &cfg, &mut rng),
            preprocess_image(&px, 6, 6, &cfg)
        );
    }

    #[test]
    fn augmentation_is_seeded_bounded_and_varies() {
        let cfg = ImageEncoderConfig::default();
        let px = ramp(16, 16);
        let a = augment_image(&px, 16, 16, &cfg, &mut rand::rngs::StdRng::seed_from_u64(1));
        let b = augment_image(&px, 16, 16, &cfg, &mut rand::rngs::StdRng::seed_from_u64(1));
        let c = augment_image(&px, 16, 16, &cfg, &mut rand::rngs::StdRng::seed_from_u64(2));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(a.iter().all(|x| (0.0..=1.0).contains(x)));
        // Brightness alone scales every value by one factor in [0.7, 1.3].
        let only_b = ImageEncoderConfig {
            crop_ratio: 1.0,
            rotation_degrees: 0.0,
            contrast: 0.0,
            saturation: 0.0,
            hue: 0.0,
            ..cfg
        };
        let dim = vec![100u8; 4 * 4 * 3];
        let out = augment_image(
            &dim,
            4,
            4,
            &only_b,
            &mut rand::rngs::StdRng::seed_from_u64(3),
        );
        let f = out[0] / (100.0 / 255.0);
        assert!((0.7..=1.3).contains(&f), "{f}");
        assert!(out.iter().all(|x| (x - out[0]).abs() < 1e-6));
    }
}
