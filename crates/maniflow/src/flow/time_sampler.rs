//! Samplers of the flow time t (ablation Table "Time Scheduler" of the paper, SPEC section 2).
//! All draw from a caller-owned seeded RNG so that training is reproducible and resumable.

use rand::Rng;
use rand_distr::{Beta, Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::ConsistencyFlowConfig;
use crate::checks::{finite, not_positive};
use crate::error::{Error, Result};

/// Distribution of the flow time t (ablation Table "Time Scheduler").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeSamplerKind {
    /// `scale * Beta(alpha, beta)` (flow-matching default).
    Beta,
    /// U[0, 1].
    Uniform,
    /// sigmoid(N(m, s)).
    Lognorm,
    /// The "mode" sampler of SD3 with scale `mode_s`.
    Mode,
    /// The cosine-map sampler of SD3.
    Cosmap,
    /// Uniform on {0, 1/T, ..., (T-1)/T} (consistency default).
    Discrete,
}

/// Declares a struct with the time samplers' parameter fields (`beta_alpha`, `beta_beta`,
/// `beta_scale`, `lognorm_m`, `lognorm_s`, `mode_s`, documented here once) between the fields
/// of its first and its second brace group. An objective's settings declared this way (without
/// `@fields`) also get `time_sampler_params(discrete_steps)`, their [`TimeSamplerParams`];
/// `sampler_settings!(@defaults Self { other fields })` builds one with the samplers' default
/// parameters (Beta(1, 1.5) cut at 0.999, logit-normal (0, 1), mode scale 1.29).
///
/// A macro rather than a `#[serde(flatten)]` field: serde's `deny_unknown_fields` does not work
/// with `flatten`, and every settings table must reject an unknown key by name.
macro_rules! sampler_settings {
    (@defaults $name:ident { $($fields:tt)* }) => {
        $name {
            $($fields)*
            beta_alpha: 1.0,
            beta_beta: 1.5,
            beta_scale: 0.999,
            lognorm_m: 0.0,
            lognorm_s: 1.0,
            mode_s: 1.29,
        }
    };
    (@fields $(#[$meta:meta])* $vis:vis struct $name:ident { $($before:tt)* } { $($after:tt)* }) => {
        $(#[$meta])*
        $vis struct $name {
            $($before)*
            /// Beta sampler alpha.
            pub beta_alpha: f64,
            /// Beta sampler beta.
            pub beta_beta: f64,
            /// Beta sampler scale (cut-off below 1).
            pub beta_scale: f64,
            /// Logit-normal location.
            pub lognorm_m: f64,
            /// Logit-normal scale.
            pub lognorm_s: f64,
            /// Mode sampler scale.
            pub mode_s: f64,
            $($after)*
        }
    };
    ($(#[$meta:meta])* $vis:vis struct $name:ident { $($before:tt)* } { $($after:tt)* }) => {
        $crate::flow::time_sampler::sampler_settings! {
            @fields $(#[$meta])* $vis struct $name { $($before)* } { $($after)* }
        }

        impl $name {
            /// The time samplers' parameters of these settings, with `discrete_steps` as T
            /// of the discrete grid.
            fn time_sampler_params(
                &self,
                discrete_steps: usize,
            ) -> $crate::flow::time_sampler::TimeSamplerParams {
                $crate::flow::time_sampler::TimeSamplerParams {
                    beta_alpha: self.beta_alpha,
                    beta_beta: self.beta_beta,
                    beta_scale: self.beta_scale,
                    lognorm_m: self.lognorm_m,
                    lognorm_s: self.lognorm_s,
                    mode_s: self.mode_s,
                    discrete_steps,
                }
            }
        }
    };
}
pub(crate) use sampler_settings;

sampler_settings! {
    @fields
    /// The parameters of every sampler kind (each kind reads its own).
    #[derive(Debug, Clone, Copy, PartialEq)]
    pub struct TimeSamplerParams {} {
        /// T of the discrete grid.
        pub discrete_steps: usize,
    }
}

impl TimeSamplerParams {
    /// Checks the parameters (finite, positive where a distribution needs it), naming
    /// `objective.<key>`.
    pub fn validate(&self) -> Result<()> {
        for (key, v) in [
            ("objective.beta_alpha", self.beta_alpha),
            ("objective.beta_beta", self.beta_beta),
            ("objective.beta_scale", self.beta_scale),
            ("objective.lognorm_m", self.lognorm_m),
            ("objective.lognorm_s", self.lognorm_s),
            ("objective.mode_s", self.mode_s),
        ] {
            finite(key, v)?;
        }
        if not_positive(self.beta_alpha) || not_positive(self.beta_beta) {
            return Err(Error::config(
                "objective.beta_alpha",
                "beta_alpha and beta_beta must be positive",
            ));
        }
        if not_positive(self.beta_scale) || self.beta_scale > 1.0 {
            return Err(Error::config("objective.beta_scale", "must be in (0, 1]"));
        }
        if not_positive(self.lognorm_s) {
            return Err(Error::config("objective.lognorm_s", "must be positive"));
        }
        Ok(())
    }
}

/// A distribution over t in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TimeSampler {
    /// `scale * Beta(alpha, beta)`.
    Beta {
        /// Alpha.
        alpha: f64,
        /// Beta.
        beta: f64,
        /// Upper cut-off.
        scale: f64,
    },
    /// U[0, 1).
    Uniform,
    /// `sigmoid(N(m, s))`.
    LogitNormal {
        /// Location.
        m: f64,
        /// Scale.
        s: f64,
    },
    /// `1 - u - s (cos^2(pi u / 2) - 1 + u)`, clipped to [0, 1].
    Mode {
        /// Scale.
        s: f64,
    },
    /// `1 - 1 / (tan(pi u / 2) + 1)`, clipped to [0, 1].
    Cosmap,
    /// Uniform on {0, 1/T, ..., (T-1)/T}.
    Discrete {
        /// T.
        steps: usize,
    },
}

impl TimeSampler {
    /// The sampler of `kind` with the parameters of `cfg`.
    pub fn from_config(kind: TimeSamplerKind, cfg: &ConsistencyFlowConfig) -> Self {
        Self::from_params(kind, &cfg.sampler_params())
    }

    /// The sampler of `kind` with parameters `p`.
    pub fn from_params(kind: TimeSamplerKind, p: &TimeSamplerParams) -> Self {
        match kind {
            TimeSamplerKind::Beta => TimeSampler::Beta {
                alpha: p.beta_alpha,
                beta: p.beta_beta,
                scale: p.beta_scale,
            },
            TimeSamplerKind::Uniform => TimeSampler::Uniform,
            TimeSamplerKind::Lognorm => TimeSampler::LogitNormal {
                m: p.lognorm_m,
                s: p.lognorm_s,
            },
            TimeSamplerKind::Mode => TimeSampler::Mode { s: p.mode_s },
            TimeSamplerKind::Cosmap => TimeSampler::Cosmap,
            TimeSamplerKind::Discrete => TimeSampler::Discrete {
                steps: p.discrete_steps,
            },
        }
    }

    /// Draws one t.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        use std::f64::consts::PI;
        match *self {
            TimeSampler::Beta { alpha, beta, scale } => {
                scale
                    * Beta::new(alpha, beta)
                        .expect("validated beta parameters")
                        .sample(rng)
            }
            TimeSampler::Uniform => rng.random::<f64>(),
            TimeSampler::LogitNormal { m, s } => {
                let z: f64 = StandardNormal.sample(rng);
                1.0 / (1.0 + (-(m + s * z)).exp())
            }
            TimeSampler::Mode { s } => {
                let u: f64 = rng.random();
                (1.0 - u - s * ((PI / 2.0 * u).cos().powi(2) - 1.0 + u)).clamp(0.0, 1.0)
            }
            TimeSampler::Cosmap => {
                let u: f64 = rng.random();
                (1.0 - 1.0 / ((PI / 2.0 * u).tan() + 1.0)).clamp(0.0, 1.0)
            }
            TimeSampler::Discrete { steps } => rng.random_range(0..steps) as f64 / steps as f64,
        }
    }

    /// Draws `n` values.
    pub fn sample_n<R: Rng + ?Sized>(&self, rng: &mut R, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.sample(rng)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn moments(s: TimeSampler, n: usize) -> (f64, f64) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let xs = s.sample_n(&mut rng, n);
        assert!(xs.iter().all(|x| (0.0..=1.0).contains(x)));
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        (mean, var)
    }

    /// Mean and variance of g(u), u ~ U[0,1], by the midpoint rule.
    fn integrate(g: impl Fn(f64) -> f64) -> (f64, f64) {
        let k = 200_000;
        let xs: Vec<f64> = (0..k).map(|i| g((i as f64 + 0.5) / k as f64)).collect();
        let m = xs.iter().sum::<f64>() / k as f64;
        (
            m,
            xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / k as f64,
        )
    }

    fn check(s: TimeSampler, mean: f64, var: f64) {
        let n = 200_000;
        let (m, v) = moments(s, n);
        // 5 standard errors of the mean; 5% on the variance.
        let se = (var / n as f64).sqrt();
        assert!((m - mean).abs() < 5.0 * se, "{s:?}: mean {m} vs {mean}");
        assert!((v - var).abs() < 0.05 * var, "{s:?}: var {v} vs {var}");
    }

    #[test]
    fn beta_matches_analytic_moments() {
        let (a, b, c): (f64, f64, f64) = (1.0, 1.5, 0.999);
        let mean = a / (a + b);
        let var = a * b / ((a + b).powi(2) * (a + b + 1.0));
        check(
            TimeSampler::Beta {
                alpha: a,
                beta: b,
                scale: c,
            },
            c * mean,
            c * c * var,
        );
    }

    #[test]
    fn uniform_matches_analytic_moments() {
        check(TimeSampler::Uniform, 0.5, 1.0 / 12.0);
    }

    #[test]
    fn discrete_matches_analytic_moments() {
        let t = 10usize;
        let vals: Vec<f64> = (0..t).map(|i| i as f64 / t as f64).collect();
        let mean = vals.iter().sum::<f64>() / t as f64;
        let var = vals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / t as f64;
        check(TimeSampler::Discrete { steps: t }, mean, var);
    }

    #[test]
    fn logit_normal_matches_numerical_moments() {
        // E[sigmoid(z)] with z ~ N(0,1), by inverse-CDF integration over u.
        let (mean, var) = integrate(|u| {
            let z = inverse_normal_cdf(u);
            1.0 / (1.0 + (-z).exp())
        });
        assert!((mean - 0.5).abs() < 1e-6);
        check(TimeSampler::LogitNormal { m: 0.0, s: 1.0 }, mean, var);
    }

    #[test]
    fn mode_and_cosmap_match_independent_moments() {
        use std::f64::consts::PI;
        // Cosmap (SD3): the density pi(t) = 2 / (pi - 2 pi t + 2 pi t^2) on [0, 1], integrated
        // directly (not through the sampler's transform of u).
        let k = 200_000;
        let grid = |g: &dyn Fn(f64) -> f64| {
            (0..k).map(|i| g((i as f64 + 0.5) / k as f64)).sum::<f64>() / k as f64
        };
        let density = |t: f64| 2.0 / (PI - 2.0 * PI * t + 2.0 * PI * t * t);
        assert!(
            (grid(&density) - 1.0).abs() < 1e-6,
            "the density integrates to 1"
        );
        let mean = grid(&|t| t * density(t));
        let var = grid(&|t| (t - mean).powi(2) * density(t));
        check(TimeSampler::Cosmap, mean, var);
        // Mode sampling is symmetric about 1/2 (f(1 - u) = 1 - f(u)), so its mean is 1/2 for
        // every s; s = 0 is the uniform distribution, s > 0 puts more mass near the middle
        // (variance below 1/12), s < 0 near the ends.
        check(TimeSampler::Mode { s: 0.0 }, 0.5, 1.0 / 12.0);
        for (s, below) in [(1.29, true), (-0.5, false)] {
            let (m, v) = moments(TimeSampler::Mode { s }, 200_000);
            assert!(
                (m - 0.5).abs() < 5.0 * (v / 200_000.0).sqrt(),
                "s {s}: mean {m}"
            );
            assert_eq!(v < 1.0 / 12.0, below, "s {s}: variance {v}");
        }
    }

    /// Acklam's rational approximation of the standard normal quantile (|error| < 1.2e-9).
    #[allow(clippy::excessive_precision)]
    fn inverse_normal_cdf(p: f64) -> f64 {
        let a = [
            -3.969683028665376e1,
            2.209460984245205e2,
            -2.759285104469687e2,
            1.383577518672690e2,
            -3.066479806614716e1,
            2.506628277459239,
        ];
        let b = [
            -5.447609879822406e1,
            1.615858368580409e2,
            -1.556989798598866e2,
            6.680131188771972e1,
            -1.328068155288572e1,
        ];
        let c = [
            -7.784894002430293e-3,
            -3.223964580411365e-1,
            -2.400758277161838,
            -2.549732539343734,
            4.374664141464968,
            2.938163982698783,
        ];
        let d = [
            7.784695709041462e-3,
            3.224671290700398e-1,
            2.445134137142996,
            3.754408661907416,
        ];
        let pl = 0.02425;
        if p < pl {
            let q = (-2.0 * p.ln()).sqrt();
            (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5])
                / ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
        } else if p <= 1.0 - pl {
            let q = p - 0.5;
            let r = q * q;
            (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q
                / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0)
        } else {
            -inverse_normal_cdf(1.0 - p)
        }
    }
}
