//! CPU kernels of the inference engine: a linear layer over packed weights that reads every
//! weight once per call (batch-1 sampling is bound by the bytes of weights it reads, not by
//! arithmetic), and the row-wise operations around it.
//!
//! The linear kernel is written once as plain Rust over fixed-size arrays and compiled three
//! times: for AVX-512 (with FMA), for AVX2 (with FMA), and portably; the fastest the CPU offers is
//! picked at run time.

use super::team::Team;

/// Output columns per weight panel: four 16-lane AVX-512 vectors.
pub const PANEL: usize = 64;
/// Input rows one pass over a panel computes (4 rows x 4 vectors = 16 accumulator registers).
const ROWS: usize = 4;

/// Storage precision of packed weights. Arithmetic is always f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightPrecision {
    /// f32 weights: results equal Burn's up to summation order.
    F32,
    /// bfloat16 weights (f32 with the low 16 mantissa bits rounded off): half the bytes to read,
    /// relative weight error below 2^-8.
    Bf16,
}

/// Weight panels: panel `p` holds columns `[64 p, 64 p + 64)` of every input row, row after row.
#[derive(Debug, Clone)]
enum Panels {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
}

/// `Linear(d_in -> d_out)` with its weight packed in panels of [`PANEL`] output columns, so a
/// pass over a panel reads it front to back. The last panel is padded with zero columns.
#[derive(Debug, Clone)]
pub struct PackedLinear {
    d_in: usize,
    d_out: usize,
    panels: Panels,
    bias: Option<Vec<f32>>,
}

/// Rounds an f32 to the nearest bfloat16 (ties to even), as its upper 16 bits.
fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    ((bits + round) >> 16) as u16
}

impl PackedLinear {
    /// Packs a weight given as `[d_in, d_out]` row-major (Burn's `Linear` layout) and an optional
    /// bias `[d_out]`.
    pub fn new(
        weight: &[f32],
        d_in: usize,
        d_out: usize,
        bias: Option<Vec<f32>>,
        precision: WeightPrecision,
    ) -> Self {
        assert_eq!(weight.len(), d_in * d_out, "weight is not [d_in, d_out]");
        if let Some(b) = &bias {
            assert_eq!(b.len(), d_out, "bias is not [d_out]");
        }
        let n_panels = d_out.div_ceil(PANEL);
        let mut packed = vec![0f32; n_panels * d_in * PANEL];
        for p in 0..n_panels {
            let c0 = p * PANEL;
            let cols = PANEL.min(d_out - c0);
            for k in 0..d_in {
                let dst = (p * d_in + k) * PANEL;
                packed[dst..dst + cols]
                    .copy_from_slice(&weight[k * d_out + c0..k * d_out + c0 + cols]);
            }
        }
        let panels = match precision {
            WeightPrecision::F32 => Panels::F32(packed),
            WeightPrecision::Bf16 => Panels::Bf16(packed.into_iter().map(to_bf16).collect()),
        };
        Self {
            d_in,
            d_out,
            panels,
            bias,
        }
    }

    /// Input width.
    pub fn d_in(&self) -> usize {
        self.d_in
    }

    /// Output width.
    pub fn d_out(&self) -> usize {
        self.d_out
    }

    /// Bytes of weights one call reads (padding included).
    pub fn weight_bytes(&self) -> usize {
        match &self.panels {
            Panels::F32(w) => w.len() * 4,
            Panels::Bf16(w) => w.len() * 2,
        }
    }

    /// `y = x W + b` for `rows` input rows, on the calling thread.
    ///
    /// # Shapes
    /// - x: `[rows, d_in]` -> `[rows, d_out]`
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let panels = 0..self.d_out.div_ceil(PANEL);
        let part = self.panels(x, rows, 0..self.d_in, panels.clone(), |_| {});
        let mut y = vec![0f32; rows * self.d_out];
        self.place(&part, rows, panels, &mut y);
        y
    }

    /// As [`PackedLinear::forward`], with the panels shared among the threads of `team`; every
    /// thread gets the whole result.
    pub fn forward_team(&self, x: &[f32], rows: usize, team: &Team) -> Vec<f32> {
        self.forward_team_then(x, rows, team, |_| {})
    }

    /// As [`PackedLinear::forward_team`], with the activation `act` applied to each thread's
    /// share of the output before it is exchanged.
    pub fn forward_team_then(
        &self,
        x: &[f32],
        rows: usize,
        team: &Team,
        act: fn(&mut [f32]),
    ) -> Vec<f32> {
        self.forward_team_part(x, rows, 0..self.d_in, 0..self.d_out, team, act)
    }

    /// `y = x[:, ks] W[ks, :] + b` for the output columns `cols` (rounded out to whole panels;
    /// the other columns of the `[rows, d_out]` result are zero), shared among the threads of
    /// `team`.
    pub fn forward_team_part(
        &self,
        x: &[f32],
        rows: usize,
        ks: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
        team: &Team,
        act: fn(&mut [f32]),
    ) -> Vec<f32> {
        let first = cols.start / PANEL;
        let n_panels = cols.end.div_ceil(PANEL).saturating_sub(first);
        let (p0, p1) = team.share(n_panels);
        let mine = self.panels(x, rows, ks, first + p0..first + p1, act);
        let mut y = vec![0f32; rows * self.d_out];
        team.exchange(mine, |tid, part| {
            let (q0, q1) = team.share_of(tid, n_panels);
            self.place(part, rows, first + q0..first + q1, &mut y);
        });
        y
    }

    /// The output columns of `panels` over the input rows `ks`, with bias and `act`, panel
    /// after panel: `[panels, rows, PANEL]`.
    fn panels(
        &self,
        x: &[f32],
        rows: usize,
        ks: std::ops::Range<usize>,
        panels: std::ops::Range<usize>,
        act: fn(&mut [f32]),
    ) -> Vec<f32> {
        assert_eq!(x.len(), rows * self.d_in, "input is not [rows, d_in]");
        let simd = Simd::detect();
        let d_in = self.d_in;
        let mut part = vec![0f32; panels.len() * rows * PANEL];
        for (p, out) in panels.zip(part.chunks_exact_mut(rows * PANEL)) {
            let span = p * d_in * PANEL..(p + 1) * d_in * PANEL;
            match &self.panels {
                Panels::F32(w) => simd.panel(x, rows, d_in, ks.clone(), &w[span], out),
                Panels::Bf16(w) => simd.panel(x, rows, d_in, ks.clone(), &w[span], out),
            }
            let c0 = p * PANEL;
            let cols = PANEL.min(self.d_out - c0);
            if let Some(bias) = &self.bias {
                for row in out.chunks_exact_mut(PANEL) {
                    for (v, b) in row.iter_mut().zip(&bias[c0..c0 + cols]) {
                        *v += b;
                    }
                }
            }
            act(out);
        }
        part
    }

    /// Copies the panel-major output of `panels` into the row-major result `y` `[rows, d_out]`.
    fn place(&self, part: &[f32], rows: usize, panels: std::ops::Range<usize>, y: &mut [f32]) {
        for (p, block) in panels.zip(part.chunks_exact(rows * PANEL)) {
            let c0 = p * PANEL;
            let cols = PANEL.min(self.d_out - c0);
            for (r, src) in block.chunks_exact(PANEL).enumerate() {
                y[r * self.d_out + c0..][..cols].copy_from_slice(&src[..cols]);
            }
        }
    }
}

/// A weight element the kernel can widen to f32.
trait Weight: Copy + Send + Sync {
    fn widen(self) -> f32;
}

impl Weight for f32 {
    #[inline(always)]
    fn widen(self) -> f32 {
        self
    }
}

impl Weight for u16 {
    #[inline(always)]
    fn widen(self) -> f32 {
        f32::from_bits((self as u32) << 16)
    }
}

/// `a * b + c`, fused where the CPU has FMA.
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

struct Unfused;
impl MulAdd for Unfused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// `R` rows of `x` times rows `ks` of one panel, added to `out` (the accumulators stay in
/// registers over the block).
#[inline(always)]
fn panel_rows<W: Weight, M: MulAdd, const R: usize>(
    x: &[f32],
    d_in: usize,
    ks: std::ops::Range<usize>,
    panel: &[W],
    out: &mut [f32],
) {
    let mut acc = [[0f32; PANEL]; R];
    for (r, acc) in acc.iter_mut().enumerate() {
        acc.copy_from_slice(&out[r * PANEL..(r + 1) * PANEL]);
    }
    let k0 = ks.start;
    for (k, w) in panel[k0 * PANEL..ks.end * PANEL]
        .chunks_exact(PANEL)
        .enumerate()
    {
        let mut wf = [0f32; PANEL];
        for (f, w) in wf.iter_mut().zip(w) {
            *f = w.widen();
        }
        for (r, acc) in acc.iter_mut().enumerate() {
            let xv = x[r * d_in + k0 + k];
            for (a, w) in acc.iter_mut().zip(&wf) {
                *a = M::mul_add(xv, *w, *a);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        out[r * PANEL..(r + 1) * PANEL].copy_from_slice(acc);
    }
}

/// Input rows of a panel block that stay in the L1 cache (128 x 64 f32 = 32 KiB) while every
/// row group passes over it.
const K_BLOCK: usize = 128;

/// All rows of `x` times one panel, [`ROWS`] rows per pass; with more rows than one pass, the
/// panel is taken in blocks of [`K_BLOCK`] input rows so that every pass reads it from L1.
#[inline(always)]
fn panel_all<W: Weight, M: MulAdd>(
    x: &[f32],
    rows: usize,
    d_in: usize,
    k_range: std::ops::Range<usize>,
    panel: &[W],
    out: &mut [f32],
) {
    out[..rows * PANEL].fill(0.0);
    let k_block = if rows > ROWS {
        K_BLOCK
    } else {
        k_range.len().max(1)
    };
    let mut k0 = k_range.start;
    while k0 < k_range.end {
        let ks = k0..(k0 + k_block).min(k_range.end);
        let mut r = 0;
        while r < rows {
            let n = ROWS.min(rows - r);
            let (x, out) = (&x[r * d_in..], &mut out[r * PANEL..]);
            let ks = ks.clone();
            match n {
                4 => panel_rows::<W, M, 4>(x, d_in, ks, panel, out),
                3 => panel_rows::<W, M, 3>(x, d_in, ks, panel, out),
                2 => panel_rows::<W, M, 2>(x, d_in, ks, panel, out),
                _ => panel_rows::<W, M, 1>(x, d_in, ks, panel, out),
            }
            r += n;
        }
        k0 = ks.end;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
unsafe fn panel_avx512<W: Weight>(
    x: &[f32],
    rows: usize,
    d_in: usize,
    ks: std::ops::Range<usize>,
    panel: &[W],
    out: &mut [f32],
) {
    panel_all::<W, Fused>(x, rows, d_in, ks, panel, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn panel_avx2<W: Weight>(
    x: &[f32],
    rows: usize,
    d_in: usize,
    ks: std::ops::Range<usize>,
    panel: &[W],
    out: &mut [f32],
) {
    panel_all::<W, Fused>(x, rows, d_in, ks, panel, out)
}

/// The instruction set the kernels run with, detected once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Simd {
    /// AVX-512F + FMA (x86-64-v4).
    Avx512,
    /// AVX2 + FMA (x86-64-v3).
    Avx2,
    /// Whatever the compilation target gives.
    Portable,
}

impl Simd {
    /// The best instruction set of this CPU (`MANIFLOW_SIMD=avx2|portable` forces a lesser one,
    /// for comparisons).
    pub fn detect() -> Self {
        static SIMD: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
        *SIMD.get_or_init(|| {
            let forced = std::env::var("MANIFLOW_SIMD").ok();
            #[cfg(target_arch = "x86_64")]
            {
                let avx512 = is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512bw")
                    && is_x86_feature_detected!("avx512vl")
                    && is_x86_feature_detected!("fma");
                let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
                match forced.as_deref() {
                    Some("portable") => return Simd::Portable,
                    Some("avx2") if avx2 => return Simd::Avx2,
                    _ => {}
                }
                if avx512 {
                    return Simd::Avx512;
                }
                if avx2 {
                    return Simd::Avx2;
                }
            }
            let _ = forced;
            Simd::Portable
        })
    }

    /// `out [rows, PANEL] = x[:, ks] panel[ks, :]` for `x` `[rows, d_in]`.
    fn panel<W: Weight>(
        self,
        x: &[f32],
        rows: usize,
        d_in: usize,
        ks: std::ops::Range<usize>,
        panel: &[W],
        out: &mut [f32],
    ) {
        assert!(
            x.len() >= rows * d_in
                && ks.end <= d_in
                && panel.len() >= d_in * PANEL
                && out.len() >= rows * PANEL
        );
        match self {
            // SAFETY: `detect` picked these only where the CPU has the features they enable.
            #[cfg(target_arch = "x86_64")]
            Simd::Avx512 => unsafe { panel_avx512(x, rows, d_in, ks, panel, out) },
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => unsafe { panel_avx2(x, rows, d_in, ks, panel, out) },
            _ => panel_all::<W, Unfused>(x, rows, d_in, ks, panel, out),
        }
    }
}

/// LayerNorm of every `d`-wide row without affine parameters (biased variance, as PyTorch).
pub fn layer_norm_rows(x: &mut [f32], d: usize, eps: f32) {
    for row in x.chunks_exact_mut(d) {
        let mean = row.iter().sum::<f32>() / d as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for v in row.iter_mut() {
            *v = (*v - mean) * inv;
        }
    }
}

/// RMSNorm of every row with a learned scale `gamma` `[d]`.
pub fn rms_norm_rows(x: &mut [f32], gamma: &[f32], eps: f32) {
    let d = gamma.len();
    for row in x.chunks_exact_mut(d) {
        let ms = row.iter().map(|v| v * v).sum::<f32>() / d as f32;
        let inv = 1.0 / (ms + eps).sqrt();
        for (v, g) in row.iter_mut().zip(gamma) {
            *v = *v * inv * g;
        }
    }
}

/// `e^x` to about 2 ulp, branch-free so that loops over it vectorise (Cody-Waite range
/// reduction to `|r| <= ln(2) / 2`, degree-6 Taylor polynomial, `2^n` from the exponent bits).
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and removing 1.5 * 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

/// `tanh(x) = 1 - 2 / (e^{2x} + 1)` over [`exp_approx`]: absolute error below 3e-7.
#[inline(always)]
pub fn tanh_approx(x: f32) -> f32 {
    1.0 - 2.0 / (exp_approx(2.0 * x) + 1.0)
}

/// GELU with the tanh approximation, in place.
pub fn gelu_tanh(x: &mut [f32]) {
    const C: f32 = 0.797_884_6; // sqrt(2 / pi)
    for v in x.iter_mut() {
        let u = *v;
        *v = 0.5 * u * (1.0 + tanh_approx(C * (u + 0.044715 * u * u * u)));
    }
}

/// SiLU `x sigmoid(x)`, in place.
pub fn silu(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v /= 1.0 + (-*v).exp();
    }
}

/// Mish `x tanh(softplus(x))`, in place.
pub fn mish(x: &mut [f32]) {
    for v in x.iter_mut() {
        let sp = if *v > 20.0 { *v } else { v.exp().ln_1p() };
        *v *= sp.tanh();
    }
}

/// Softmax of one row, in place.
pub fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(
        w: &[f32],
        b: Option<&[f32]>,
        x: &[f32],
        rows: usize,
        d_in: usize,
        d_out: usize,
    ) -> Vec<f32> {
        let mut y = vec![0f32; rows * d_out];
        for r in 0..rows {
            for j in 0..d_out {
                let mut s = b.map_or(0.0, |b| b[j]) as f64;
                for k in 0..d_in {
                    s += x[r * d_in + k] as f64 * w[k * d_out + j] as f64;
                }
                y[r * d_out + j] = s as f32;
            }
        }
        y
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn packed_linear_matches_a_naive_matmul_for_ragged_shapes() {
        // Widths that are not multiples of the panel, row counts around the 4-row pass, and an
        // input width of several K blocks.
        for &(d_in, d_out) in &[(1, 1), (7, 65), (70, 130), (33, 64), (300, 70)] {
            for rows in [1, 3, 4, 5, 9] {
                let w = values(d_in * d_out, 1);
                let b = values(d_out, 2);
                let x = values(rows * d_in, 3);
                let want = naive(&w, Some(&b), &x, rows, d_in, d_out);
                let got = PackedLinear::new(&w, d_in, d_out, Some(b.clone()), WeightPrecision::F32)
                    .forward(&x, rows);
                let err = want
                    .iter()
                    .zip(&got)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                // f32 rounding of sums of d_in products of values in [-1, 1].
                let tol = 1e-5 * (d_in as f32).sqrt().max(1.0);
                assert!(err < tol, "{d_in}x{d_out}, {rows} rows: {err}");
                let no_bias = PackedLinear::new(&w, d_in, d_out, None, WeightPrecision::F32)
                    .forward(&x, rows);
                let want = naive(&w, None, &x, rows, d_in, d_out);
                let err = want
                    .iter()
                    .zip(&no_bias)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(err < tol, "{d_in}x{d_out}, {rows} rows, no bias: {err}");
            }
        }
    }

    #[test]
    fn bf16_weights_round_to_nearest_and_stay_within_their_error_bound() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        let (d_in, d_out, rows) = (96, 80, 2);
        let w = values(d_in * d_out, 4);
        let x = values(rows * d_in, 5);
        let want = naive(&w, None, &x, rows, d_in, d_out);
        let got = PackedLinear::new(&w, d_in, d_out, None, WeightPrecision::Bf16).forward(&x, rows);
        // Each product carries a relative error of at most 2^-9; the sum of |x w| bounds it.
        for r in 0..rows {
            for j in 0..d_out {
                let bound: f32 = (0..d_in)
                    .map(|k| (x[r * d_in + k] * w[k * d_out + j]).abs())
                    .sum::<f32>()
                    / 512.0;
                let e = (want[r * d_out + j] - got[r * d_out + j]).abs();
                assert!(e <= bound + 1e-6, "({r}, {j}): {e} > {bound}");
            }
        }
        let any_diff = want.iter().zip(&got).any(|(a, b)| a != b);
        assert!(any_diff, "bf16 weights gave exactly the f32 result");
    }

    #[test]
    fn every_instruction_set_gives_the_same_result() {
        let (d_in, d_out, rows) = (40, 100, 6);
        let w = values(d_in * d_out, 6);
        let x = values(rows * d_in, 7);
        let lin = PackedLinear::new(&w, d_in, d_out, None, WeightPrecision::F32);
        let Panels::F32(panels) = &lin.panels else {
            unreachable!()
        };
        let run = |simd: Simd| {
            let mut out = vec![0f32; rows * PANEL];
            simd.panel(&x, rows, d_in, 0..d_in, &panels[..d_in * PANEL], &mut out);
            out
        };
        let portable = run(Simd::Portable);
        let best = run(Simd::detect());
        let err = portable
            .iter()
            .zip(&best)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn exp_and_tanh_approximations_are_accurate_over_their_range() {
        let mut worst_exp = 0f64;
        let mut worst_tanh = 0f64;
        for i in -100_000..=100_000 {
            let x = i as f32 * 8e-4; // [-80, 80]
            let e = exp_approx(x) as f64;
            let want = (x as f64).exp();
            worst_exp = worst_exp.max((e - want).abs() / want);
            let y = x / 8.0; // [-10, 10]
            worst_tanh = worst_tanh.max((tanh_approx(y) as f64 - (y as f64).tanh()).abs());
        }
        assert!(worst_exp < 5e-7, "exp relative error {worst_exp}");
        assert!(worst_tanh < 3e-7, "tanh absolute error {worst_tanh}");
        assert_eq!(tanh_approx(100.0), 1.0);
        assert_eq!(tanh_approx(-100.0), -1.0);
    }

    #[test]
    fn row_operations_match_their_formulas() {
        let mut x = vec![1.0, 2.0, 3.0, 4.0];
        layer_norm_rows(&mut x, 4, 0.0);
        let s = 1.25f32.sqrt();
        for (v, want) in x.iter().zip([-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s]) {
            assert!((v - want).abs() < 1e-6);
        }
        let mut x = vec![3.0, 4.0];
        rms_norm_rows(&mut x, &[1.0, 2.0], 0.0);
        let rms = 12.5f32.sqrt();
        assert!((x[0] - 3.0 / rms).abs() < 1e-6 && (x[1] - 8.0 / rms).abs() < 1e-6);
        let mut x = vec![0.0, 1.0, -1.0];
        softmax(&mut x);
        let z = 1.0 + 1f32.exp() + (-1f32).exp();
        assert!((x[1] - 1f32.exp() / z).abs() < 1e-6);
        let mut x = vec![1.0];
        gelu_tanh(&mut x);
        assert!((x[0] - 0.841_192).abs() < 1e-5);
        let mut x = vec![1.0];
        silu(&mut x);
        assert!((x[0] - 0.731_058_6).abs() < 1e-6);
        let mut x = vec![1.0];
        mish(&mut x);
        assert!((x[0] - 0.865_098_4).abs() < 1e-6);
    }
}
