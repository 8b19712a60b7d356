//! Point-cloud preprocessing: workspace crop and farthest point sampling (FPS) to the context
//! length. FPS starts at the first point and measures distance on xyz, like pytorch3d's
//! `sample_farthest_points` used by the reference; it is deterministic.

use super::normalizer::ChannelNormalizer;

/// Keeps the points whose xyz lies inside the box `[lo, hi]`.
///
/// `points` holds `channels` values per point; the result has the same layout.
pub fn crop(points: &[f32], channels: usize, lo: [f32; 3], hi: [f32; 3]) -> Vec<f32> {
    points
        .chunks(channels)
        .filter(|p| (0..3).all(|i| p[i] >= lo[i] && p[i] <= hi[i]))
        .flatten()
        .copied()
        .collect()
}

/// Indices of `k` points chosen by farthest point sampling on xyz, starting at point 0. When the
/// cloud has fewer than `k` points, indices cycle through it (so the result always has `k`).
pub fn farthest_point_indices(points: &[f32], channels: usize, k: usize) -> Vec<usize> {
    let n = points.len() / channels;
    if n == 0 || k == 0 {
        return Vec::new();
    }
    if n <= k {
        return (0..k).map(|i| i % n).collect();
    }
    let xyz = |i: usize| {
        [
            points[i * channels],
            points[i * channels + 1],
            points[i * channels + 2],
        ]
    };
    let mut dist = vec![f32::INFINITY; n];
    let mut chosen = Vec::with_capacity(k);
    let mut current = 0usize;
    for _ in 0..k {
        chosen.push(current);
        let c = xyz(current);
        let mut best = (0usize, -1.0f32);
        for (i, d) in dist.iter_mut().enumerate() {
            let p = xyz(i);
            let dd = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
            if dd < *d {
                *d = dd;
            }
            if *d > best.1 {
                best = (i, *d);
            }
        }
        current = best.0;
    }
    chosen
}

/// Gathers points by index.
pub fn gather(points: &[f32], channels: usize, idx: &[usize]) -> Vec<f32> {
    idx.iter()
        .flat_map(|&i| points[i * channels..(i + 1) * channels].iter().copied())
        .collect()
}

/// Reduces one raw frame `[n, c_in]` to `[k, c_out]`: crop, normalise (all stored channels), FPS
/// on normalised xyz, keep the first `c_out` channels (an empty crop keeps the raw cloud).
/// Shared by training and inference.
pub fn preprocess_points(
    raw: &[f32],
    c_in: usize,
    c_out: usize,
    k: usize,
    crop_box: Option<([f32; 3], [f32; 3])>,
    norm: &ChannelNormalizer,
) -> Vec<f32> {
    let mut pts = match crop_box {
        Some((lo, hi)) => {
            let kept = crop(raw, c_in, lo, hi);
            // An empty crop keeps the raw cloud rather than producing no tokens.
            if kept.is_empty() {
                raw.to_vec()
            } else {
                kept
            }
        }
        None => raw.to_vec(),
    };
    norm.normalize_in_place(&mut pts, c_in);
    let idx = farthest_point_indices(&pts, c_in, k);
    let sel = gather(&pts, c_in, &idx);
    if c_in == c_out {
        sel
    } else {
        sel.chunks(c_in)
            .flat_map(|p| p[..c_out].iter().copied())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fps_picks_extremes_first() {
        // A line of points 0..10 on x: FPS from 0 picks 9 next, then the middle (4 or 5).
        let pts: Vec<f32> = (0..10).flat_map(|i| [i as f32, 0.0, 0.0]).collect();
        let idx = farthest_point_indices(&pts, 3, 3);
        assert_eq!(idx[0], 0);
        assert_eq!(idx[1], 9);
        assert!(idx[2] == 4 || idx[2] == 5);
    }

    #[test]
    fn fps_cycles_when_too_few_points() {
        let pts = vec![0.0; 6];
        assert_eq!(farthest_point_indices(&pts, 3, 5), vec![0, 1, 0, 1, 0]);
    }

    #[test]
    fn crop_keeps_inside_points_with_colour() {
        let pts = vec![0.0, 0.0, 0.0, 9.0, 9.0, 9.0, 2.0, 2.0, 2.0, 1.0, 1.0, 1.0];
        let out = crop(&pts, 6, [-1.0; 3], [1.0; 3]);
        assert_eq!(out, vec![0.0, 0.0, 0.0, 9.0, 9.0, 9.0]);
    }
}
