//! The point-cloud + proprioception encoder ([`ObsEncoder`]) on the engine: the same pointwise
//! MLP, point tokens, pooled token and state MLP, over packed weights.

use super::kernels::{layer_norm_rows, PackedLinear, WeightPrecision};
use super::team::Team;
use super::{pack, param1, Affine};
use crate::nn::pointnet::ObsEncoder;

/// One pointwise stage: linear, optional LayerNorm (eps 1e-5, affine), optional ReLU.
#[derive(Debug, Clone)]
struct Stage {
    linear: PackedLinear,
    norm: Option<Affine>,
    relu: bool,
}

/// [`ObsEncoder`]'s weights, packed.
#[derive(Debug, Clone)]
pub struct HostObsEncoder {
    stages: Vec<Stage>,
    final_norm: Option<Affine>,
    state_mlp: Vec<PackedLinear>,
    context_points: usize,
    global_token: bool,
    point_channels: usize,
    /// Names of the point-cloud and state features.
    pub inputs: (String, String),
}

fn affine(norm: &burn::nn::LayerNorm) -> Affine {
    Affine {
        gamma: param1(&norm.gamma),
        beta: norm.beta.as_ref().map(param1),
    }
}

impl HostObsEncoder {
    /// Copies and packs the encoder's weights.
    pub fn new(enc: &ObsEncoder, precision: WeightPrecision) -> Self {
        let mut stages: Vec<Stage> = enc
            .extractor
            .stages
            .iter()
            .map(|s| Stage {
                linear: pack(&s.linear, precision),
                norm: s.norm.as_ref().map(affine),
                relu: s.relu,
            })
            .collect();
        stages.push(Stage {
            linear: pack(&enc.extractor.final_projection, precision),
            norm: None,
            relu: false,
        });
        Self {
            stages,
            final_norm: enc.extractor.final_norm.as_ref().map(affine),
            state_mlp: enc.state_mlp.iter().map(|l| pack(l, precision)).collect(),
            context_points: enc.context_points,
            global_token: enc.global_token,
            point_channels: enc.point_channels,
            inputs: enc.inputs.clone(),
        }
    }

    /// Channels per point.
    pub fn point_channels(&self) -> usize {
        self.point_channels
    }

    /// Tokens per observation step for `n_in` input points.
    pub fn tokens_per_step(&self, n_in: usize) -> usize {
        n_in.min(self.context_points) + usize::from(self.global_token)
    }

    /// Context tokens from preprocessed inputs.
    ///
    /// # Shapes
    /// - points: `[batch, steps, n_in * point_channels]`, state: `[batch, steps, state_dim]` ->
    ///   `[batch, steps * tokens_per_step, point_feature + state_feature]` (as
    ///   [`ObsEncoder::tokens`])
    pub fn tokens(
        &self,
        points: &[f32],
        state: &[f32],
        batch: usize,
        steps: usize,
        team: &Team,
    ) -> (Vec<f32>, usize) {
        let frames = batch * steps;
        let n_in = points.len() / (frames * self.point_channels);
        let mut x = points.to_vec();
        for stage in &self.stages {
            x = stage.linear.forward_team(&x, frames * n_in, team);
            let d = stage.linear.d_out();
            if let Some(norm) = &stage.norm {
                norm_rows(&mut x, d, norm);
            }
            if stage.relu {
                x.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
        let f = self.stages.last().map_or(0, |s| s.linear.d_out());
        if let Some(norm) = &self.final_norm {
            norm_rows(&mut x, f, norm);
        }
        let mut s = state.to_vec();
        let last = self.state_mlp.len().saturating_sub(1);
        for (i, layer) in self.state_mlp.iter().enumerate() {
            s = layer.forward_team(&s, frames, team);
            if i < last {
                s.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
        let sw = s.len() / frames;
        let n = n_in.min(self.context_points);
        let per_frame = n + usize::from(self.global_token);
        let width = f + sw;
        let mut out = Vec::with_capacity(frames * per_frame * width);
        for fr in 0..frames {
            let feats = &x[fr * n_in * f..(fr + 1) * n_in * f];
            let state = &s[fr * sw..(fr + 1) * sw];
            for p in 0..n {
                out.extend_from_slice(&feats[p * f..(p + 1) * f]);
                out.extend_from_slice(state);
            }
            if self.global_token {
                let mut pooled = vec![f32::NEG_INFINITY; f];
                for p in feats.chunks_exact(f) {
                    for (m, v) in pooled.iter_mut().zip(p) {
                        *m = m.max(*v);
                    }
                }
                out.extend(pooled);
                out.extend_from_slice(state);
            }
        }
        (out, width)
    }
}

/// LayerNorm of every row with affine parameters, eps 1e-5 (Burn's `LayerNorm` default, which
/// the encoder uses).
fn norm_rows(x: &mut [f32], d: usize, norm: &Affine) {
    layer_norm_rows(x, d, 1e-5);
    for row in x.chunks_exact_mut(d) {
        for (i, v) in row.iter_mut().enumerate() {
            *v = *v * norm.gamma[i] + norm.beta.as_ref().map_or(0.0, |b| b[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::host;
    use super::super::team::TeamPool;
    use super::*;
    use crate::nn::pointnet::EncoderConfig;
    use burn::module::Module;
    use burn::tensor::{Device, Distribution, Tensor};

    #[test]
    fn host_encoder_equals_burn_encoder_with_and_without_the_pooled_token() {
        let device = Device::flex();
        for global_points in [0, 10] {
            let cfg = EncoderConfig {
                context_points: 6,
                global_points,
                ..EncoderConfig::default()
            };
            let (pc, st) = (("point_cloud", 3), ("agent_pos", 5));
            let enc = ObsEncoder::new(pc, st, &cfg, &device)
                .map(&mut crate::weights::tests_support::Perturb { std: 0.1, seed: 9 });
            let n_in = cfg.fps_points();
            let points =
                Tensor::<4>::random([2, 2, n_in, 3], Distribution::Normal(0.0, 1.0), &device);
            let state = Tensor::<3>::random([2, 2, 5], Distribution::Normal(0.0, 1.0), &device);
            let want = host(&enc.forward(points.clone(), state.clone()));
            let host_enc = HostObsEncoder::new(&enc, WeightPrecision::F32);
            let (p, s) = (host(&points), host(&state));
            let (got, width) = TeamPool::global().run(false, |team| {
                let out = host_enc.tokens(&p, &s, 2, 2, team);
                team.is_leader().then_some(out)
            });
            assert_eq!(width, cfg.token_dim());
            assert_eq!(got.len(), want.len());
            let err = want
                .iter()
                .zip(&got)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-5, "global_points {global_points}: {err}");
        }
    }
}
