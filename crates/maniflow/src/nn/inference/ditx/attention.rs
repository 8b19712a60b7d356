//! The engine's attention: self-attention over the action tokens, cross-attention to the
//! context's keys and values, and cross-attention through the weights (scores `(q Wk^T) X^T`,
//! output `(P X) Wv`) for a batch-1 context.

use super::super::kernels::{layer_norm_rows, softmax, PackedLinear};
use super::super::team::Team;
use super::super::Affine;
use super::DitxEngine;

impl DitxEngine {
    /// Per-head LayerNorm of queries `[rows, width]` (eps 1e-5, as `CrossAttention`'s).
    pub(super) fn head_norm(&self, q: &mut [f32], norm: &Affine) {
        let hd = self.width / self.n_head;
        for head in q.chunks_exact_mut(hd) {
            layer_norm_rows(head, hd, 1e-5);
            for (i, v) in head.iter_mut().enumerate() {
                *v = *v * norm.gamma[i] + norm.beta.as_ref().map_or(0.0, |b| b[i]);
            }
        }
    }

    /// Cross-attention of batch-1 queries `[horizon, width]` without keys or values: per head,
    /// scores `(q_h Wk_h^T) X^T / sqrt(head_dim)` and output `(P_h X) Wv_h + bv_h` (the key bias
    /// shifts every score of a query alike, which the softmax ignores). Heads merged back:
    /// `[horizon, width]`.
    pub(super) fn attend_through_weights(
        &self,
        q: &[f32],
        k_t: &PackedLinear,
        v: &PackedLinear,
        x_t: &PackedLinear,
        x: &PackedLinear,
        team: &Team,
    ) -> Vec<f32> {
        let (w, hz) = (self.width, self.horizon);
        let hd = w / self.n_head;
        let heads = 0..self.n_head;
        let qk: Vec<f32> = heads
            .clone()
            .flat_map(|h| k_t.forward_team_part(q, hz, h * hd..(h + 1) * hd, 0..w, team, |_| {}))
            .collect();
        let mut p = x_t.forward_team(&qk, self.n_head * hz, team);
        let scale = 1.0 / (hd as f32).sqrt();
        for row in p.chunks_exact_mut(x_t.d_out()) {
            row.iter_mut().for_each(|s| *s *= scale);
            softmax(row);
        }
        let px = x.forward_team(&p, self.n_head * hz, team);
        let mut out = vec![0f32; hz * w];
        for h in heads {
            let cols = h * hd..(h + 1) * hd;
            let y = v.forward_team_part(
                &px[h * hz * w..(h + 1) * hz * w],
                hz,
                0..w,
                cols.clone(),
                team,
                |_| {},
            );
            for i in 0..hz {
                out[i * w + cols.start..i * w + cols.end]
                    .copy_from_slice(&y[i * w + cols.start..i * w + cols.end]);
            }
        }
        out
    }

    /// Self-attention of the action tokens from fused q/k/v rows `[batch * horizon, 3 width]`,
    /// heads merged back: `[batch * horizon, width]`.
    pub(super) fn self_attention(&self, qkv: &[f32], batch: usize) -> Vec<f32> {
        let (w, hz) = (self.width, self.horizon);
        let hd = w / self.n_head;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut out = vec![0f32; batch * hz * w];
        let mut p = vec![0f32; hz];
        for b in 0..batch {
            for head in 0..self.n_head {
                let at = |i: usize, part: usize| {
                    &qkv[(b * hz + i) * 3 * w + part * w + head * hd..][..hd]
                };
                for i in 0..hz {
                    let o = &mut out[(b * hz + i) * w + head * hd..][..hd];
                    attend(at(i, 0), |j| at(j, 1), |j| at(j, 2), scale, &mut p, o);
                }
            }
        }
        out
    }

    /// Cross-attention of queries `[batch * horizon, width]` to keys/values `[batch, heads,
    /// len, head_dim]`, heads merged back: `[batch * horizon, width]`.
    pub(super) fn cross_attention(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        len: usize,
    ) -> Vec<f32> {
        let (w, hz) = (self.width, self.horizon);
        let hd = w / self.n_head;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut out = vec![0f32; batch * hz * w];
        let mut p = vec![0f32; len];
        for b in 0..batch {
            for head in 0..self.n_head {
                let base = (b * self.n_head + head) * len * hd;
                let (k, v) = (&k[base..base + len * hd], &v[base..base + len * hd]);
                for i in 0..hz {
                    let q = &q[(b * hz + i) * w + head * hd..][..hd];
                    let o = &mut out[(b * hz + i) * w + head * hd..][..hd];
                    let (key, value) = (
                        |j: usize| &k[j * hd..(j + 1) * hd],
                        |j: usize| &v[j * hd..(j + 1) * hd],
                    );
                    attend(q, key, value, scale, &mut p, o);
                }
            }
        }
        out
    }
}

/// `o = sum_j softmax_j(scale q . key(j)) value(j)` over the `p.len()` keys (`p` is scratch).
pub(super) fn attend<'a>(
    q: &[f32],
    key: impl Fn(usize) -> &'a [f32],
    value: impl Fn(usize) -> &'a [f32],
    scale: f32,
    p: &mut [f32],
    o: &mut [f32],
) {
    for (j, p) in p.iter_mut().enumerate() {
        *p = dot(q, key(j)) * scale;
    }
    softmax(p);
    for (j, p) in p.iter().enumerate() {
        axpy(*p, value(j), o);
    }
}

/// Dot product over 16 independent partial sums (so that it vectorises).
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += a[i] * b[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

pub(super) fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}
