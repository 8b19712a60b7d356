//! Per-channel affine normaliser `y = x * scale + offset`, fitted on the whole replay buffer
//! (SPEC section 5) and stored with the policy. "limits" maps each last-dimension channel's
//! [min, max] to [-1, 1]; a channel whose range is below 1e-4 is only centred (`y = x - min`).
//! "gaussian" maps mean/std to 0/1; a channel with std below 1e-4 is only centred.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Range below which a channel is treated as constant.
pub const RANGE_EPS: f32 = 1e-4;

/// Normaliser fitted on the replay buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormalizerMode {
    /// Each channel's [min, max] to [-1, 1].
    Limits,
    /// Each channel to zero mean, unit variance.
    Gaussian,
}

/// Affine normaliser of one key, per last-dimension channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelNormalizer {
    /// Multiplier per channel.
    pub scale: Vec<f32>,
    /// Offset per channel.
    pub offset: Vec<f32>,
    /// Fitted statistics per channel: min.
    pub min: Vec<f32>,
    /// Fitted statistics per channel: max.
    pub max: Vec<f32>,
    /// Fitted statistics per channel: mean.
    pub mean: Vec<f32>,
    /// Fitted statistics per channel: standard deviation (population).
    pub std: Vec<f32>,
}

impl ChannelNormalizer {
    /// The normaliser that leaves `channels` channels as they are (statistics of a unit range
    /// around 0): for benchmarks and tests that act without data.
    pub fn identity(channels: usize) -> Self {
        Self {
            scale: vec![1.0; channels],
            offset: vec![0.0; channels],
            min: vec![-1.0; channels],
            max: vec![1.0; channels],
            mean: vec![0.0; channels],
            std: vec![1.0; channels],
        }
    }

    /// Fits on `data` whose last dimension has `channels` entries.
    pub fn fit(data: &[f32], channels: usize, mode: NormalizerMode) -> Self {
        let n = (data.len() / channels.max(1)).max(1) as f64;
        let mut min = vec![f32::INFINITY; channels];
        let mut max = vec![f32::NEG_INFINITY; channels];
        let mut sum = vec![0f64; channels];
        let mut sq = vec![0f64; channels];
        for (i, &v) in data.iter().enumerate() {
            let c = i % channels;
            min[c] = min[c].min(v);
            max[c] = max[c].max(v);
            sum[c] += v as f64;
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        for (i, &v) in data.iter().enumerate() {
            let c = i % channels;
            sq[c] += (v as f64 - mean[c]).powi(2);
        }
        let std: Vec<f32> = sq.iter().map(|s| (s / n).sqrt() as f32).collect();
        let mean: Vec<f32> = mean.into_iter().map(|m| m as f32).collect();
        let (mut scale, mut offset) = (vec![0f32; channels], vec![0f32; channels]);
        for c in 0..channels {
            match mode {
                NormalizerMode::Limits => {
                    // Values near +-3e38 overflow the range to infinity and the scale to 0;
                    // `check_fitted` reports that.
                    let range = max[c] - min[c];
                    if range < RANGE_EPS {
                        scale[c] = 1.0;
                        offset[c] = -min[c];
                    } else {
                        scale[c] = 2.0 / range;
                        offset[c] = -1.0 - scale[c] * min[c];
                    }
                }
                NormalizerMode::Gaussian => {
                    let s = if std[c] < RANGE_EPS { 1.0 } else { std[c] };
                    scale[c] = 1.0 / s;
                    offset[c] = -mean[c] * scale[c];
                }
            }
        }
        Self {
            scale,
            offset,
            min,
            max,
            mean,
            std,
        }
    }

    /// Checks that a fitted normaliser maps its data's range to finite values and back: a
    /// channel whose values are so large (beyond about 1e30) that its scale underflows f32, or
    /// whose offset overflows, would turn every value into the same number or into infinity.
    /// Returns the first bad channel in words.
    pub fn check_fitted(&self) -> std::result::Result<(), String> {
        for c in 0..self.channels() {
            let (lo, hi) = (self.min[c], self.max[c]);
            let round_trip = |x: f32| {
                let y = x * self.scale[c] + self.offset[c];
                let back = (y - self.offset[c]) / self.scale[c];
                y.is_finite()
                    && back.is_finite()
                    && (back - x).abs() <= 1e-3 * (hi - lo).abs().max(1.0)
            };
            let normal = self.scale[c].is_normal() && self.offset[c].is_finite();
            if !(normal && round_trip(lo) && round_trip(hi)) {
                return Err(format!(
                    "channel {c} ranges over [{lo:e}, {hi:e}]: too large to normalise in float32 \
                     (values must stay within about +-1e30)"
                ));
            }
        }
        Ok(())
    }

    /// Number of channels.
    pub fn channels(&self) -> usize {
        self.scale.len()
    }

    /// Normalises `data` in place (last dimension = channels; only the first `channels()` entries
    /// of each group of `stride` values are touched, so xyz of an xyz+rgb cloud can be handled).
    pub fn normalize_in_place(&self, data: &mut [f32], stride: usize) {
        let c = self.channels();
        for row in data.chunks_mut(stride) {
            for (j, v) in row.iter_mut().take(c).enumerate() {
                *v = *v * self.scale[j] + self.offset[j];
            }
        }
    }

    /// Inverse of [`normalize_in_place`](Self::normalize_in_place) with stride = channels.
    pub fn unnormalize_in_place(&self, data: &mut [f32]) {
        let c = self.channels();
        for (i, v) in data.iter_mut().enumerate() {
            *v = (*v - self.offset[i % c]) / self.scale[i % c];
        }
    }
}

/// The normalisers of every key the policy reads or writes (`point_cloud`, `agent_pos`, `action`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Normalizer {
    /// Per key.
    pub keys: BTreeMap<String, ChannelNormalizer>,
}

impl Normalizer {
    /// Identity normalisers ([`ChannelNormalizer::identity`]) for `(key, channels)` pairs.
    pub fn identity<'a>(keys: impl IntoIterator<Item = (&'a str, usize)>) -> Self {
        Self {
            keys: keys
                .into_iter()
                .map(|(k, c)| (k.to_string(), ChannelNormalizer::identity(c)))
                .collect(),
        }
    }

    /// The normaliser of `key`, or an error naming it.
    pub fn get(&self, key: &str) -> Result<&ChannelNormalizer> {
        self.keys.get(key).ok_or_else(|| Error::Checkpoint {
            path: "normalizer".into(),
            reason: format!(
                "no normaliser for key `{key}` (have: {})",
                self.keys.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        })
    }

    /// Checks a loaded normaliser against the shapes it must serve: `channels` per key (e.g.
    /// `[("point_cloud", &[3, 6]), ("agent_pos", &[9]), ("action", &[4])]`), every vector of a key
    /// as long as its channel count, scales finite and non-zero, offsets finite. A normaliser that
    /// fails would map actions wrongly or to NaN; `source` names the file in the error.
    pub fn validate(&self, channels: &[(&str, &[usize])], source: &std::path::Path) -> Result<()> {
        let bad = |reason: String| Error::Checkpoint {
            path: source.to_path_buf(),
            reason,
        };
        for &(key, allowed) in channels {
            let n = self
                .get(key)
                .map_err(|_| bad(format!("no normaliser for `{key}`")))?;
            let c = n.scale.len();
            if !allowed.contains(&c) {
                return Err(bad(format!(
                    "`{key}` has {c} channels, the config needs {allowed:?}"
                )));
            }
            for (field, v) in [
                ("offset", &n.offset),
                ("min", &n.min),
                ("max", &n.max),
                ("mean", &n.mean),
                ("std", &n.std),
            ] {
                if v.len() != c {
                    return Err(bad(format!(
                        "`{key}.{field}` has {} entries, `{key}.scale` has {c}",
                        v.len()
                    )));
                }
            }
            if let Some(i) = n.scale.iter().position(|s| !s.is_finite() || *s == 0.0) {
                return Err(bad(format!(
                    "`{key}.scale[{i}]` is {}; it must be finite and non-zero",
                    n.scale[i]
                )));
            }
            if let Some(i) = n.offset.iter().position(|s| !s.is_finite()) {
                return Err(bad(format!("`{key}.offset[{i}]` is {}", n.offset[i])));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 10: data near +-3e38 is finite but its range is not: an error naming the channel,
    /// not a normaliser that maps everything to one value.
    #[test]
    fn values_near_the_f32_limit_are_refused() {
        let data = [-3.0e38f32, 1.0, 3.0e38, 2.0];
        let n = ChannelNormalizer::fit(&data, 2, NormalizerMode::Limits);
        let e = n.check_fitted().unwrap_err();
        assert!(e.contains("channel 0") && e.contains("float32"), "{e}");
        let ok = ChannelNormalizer::fit(&[-1.0e20, 0.0, 1.0e20, 1.0], 2, NormalizerMode::Limits);
        assert!(ok.check_fitted().is_ok());
        let g = ChannelNormalizer::fit(&data, 2, NormalizerMode::Gaussian);
        assert!(g.check_fitted().is_err());
    }

    #[test]
    fn validate_names_the_bad_vector() {
        let ok = ChannelNormalizer::fit(&[0.0, 1.0, 2.0, 4.0], 2, NormalizerMode::Limits);
        let mut n = Normalizer::default();
        n.keys.insert("action".into(), ok.clone());
        let src = std::path::Path::new("normalizer.json");
        assert!(n.validate(&[("action", &[2])], src).is_ok());
        let e = n
            .validate(&[("action", &[3])], src)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("2 channels") && e.contains("normalizer.json"),
            "{e}"
        );
        let mut zero = ok.clone();
        zero.scale[1] = 0.0;
        n.keys.insert("action".into(), zero);
        let e = n
            .validate(&[("action", &[2])], src)
            .unwrap_err()
            .to_string();
        assert!(e.contains("action.scale[1]"), "{e}");
        let mut short = ok;
        short.offset.pop();
        n.keys.insert("action".into(), short);
        let e = n
            .validate(&[("action", &[2])], src)
            .unwrap_err()
            .to_string();
        assert!(e.contains("action.offset"), "{e}");
    }

    #[test]
    fn limits_round_trip_and_constant_channel() {
        // Two channels: ch0 in [-2, 6], ch1 constant 3.
        let data = vec![-2.0, 3.0, 6.0, 3.0, 2.0, 3.0];
        let n = ChannelNormalizer::fit(&data, 2, NormalizerMode::Limits);
        let mut x = data.clone();
        n.normalize_in_place(&mut x, 2);
        assert_eq!(x, vec![-1.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        assert_eq!((n.scale[1], n.offset[1]), (1.0, -3.0));
        n.unnormalize_in_place(&mut x);
        for (a, b) in x.iter().zip(&data) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn gaussian_maps_to_zero_mean_unit_std() {
        let data = vec![1.0, 10.0, 3.0, 10.0, 5.0, 10.0];
        let n = ChannelNormalizer::fit(&data, 2, NormalizerMode::Gaussian);
        let mut x = data.clone();
        n.normalize_in_place(&mut x, 2);
        let ch0: Vec<f32> = x.iter().step_by(2).copied().collect();
        let mean: f32 = ch0.iter().sum::<f32>() / 3.0;
        let var: f32 = ch0.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 3.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
        // Constant channel: centred, not scaled.
        assert!(x.iter().skip(1).step_by(2).all(|v| v.abs() < 1e-6));
        n.unnormalize_in_place(&mut x);
        assert!((x[2] - 3.0).abs() < 1e-5);
    }

    #[test]
    fn stride_leaves_colour_untouched() {
        let n = ChannelNormalizer {
            scale: vec![2.0],
            offset: vec![1.0],
            min: vec![0.0],
            max: vec![1.0],
            mean: vec![0.0],
            std: vec![1.0],
        };
        let mut x = vec![1.0, 5.0, 2.0, 6.0];
        n.normalize_in_place(&mut x, 2);
        assert_eq!(x, vec![3.0, 5.0, 5.0, 6.0]);
    }
}
