//! The papers' evaluation protocol (DP3, ManiFlow): a run is evaluated closed-loop every
//! `train.eval_every` epochs on fixed seeds; its score is the mean of the top-5 evaluations, and a
//! setup is reported as mean +- std of that score over training seeds. The final checkpoint's
//! rate and the best single evaluation are reported beside it.

use serde::{Deserialize, Serialize};

use super::metrics::MetricsLine;

/// Evaluations averaged for the headline score (DP3 / ManiFlow: the 5 best).
pub const TOP_K: usize = 5;

/// The protocol score of one run at one Euler step count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunScore {
    /// Euler steps per policy call of these evaluations.
    pub inference_steps: usize,
    /// Number of evaluations.
    pub evaluations: usize,
    /// Success rate of the last evaluation (the final checkpoint: training always evaluates at
    /// its last step).
    pub final_rate: f64,
    /// Step of the last evaluation.
    pub final_step: usize,
    /// Best single evaluation.
    pub best: f64,
    /// Mean of the `TOP_K` best evaluations (all of them if there are fewer).
    pub top5_mean: f64,
    /// Training steps of the evaluations averaged in `top5_mean`, best first.
    pub top5_steps: Vec<usize>,
}

/// Scores each step count that appears in the evaluation lines of a run's `metrics.jsonl`
/// (sorted by step count). Lines without `eval_steps` (older runs) count as `default_steps`.
pub fn score_run(lines: &[MetricsLine], default_steps: usize) -> Vec<RunScore> {
    let mut by_steps: std::collections::BTreeMap<usize, Vec<(usize, f64)>> = Default::default();
    for l in lines {
        if let Some(rate) = l.success_rate {
            by_steps
                .entry(l.eval_steps.unwrap_or(default_steps))
                .or_default()
                .push((l.step, rate));
        }
    }
    by_steps
        .into_iter()
        .map(|(inference_steps, mut evals)| {
            evals.sort_by_key(|e| e.0);
            let &(final_step, final_rate) = evals.last().expect("non-empty group");
            let mut ranked = evals.clone();
            // Best first; among equal rates the earlier evaluation first (stable sort).
            ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
            let top: Vec<(usize, f64)> = ranked.into_iter().take(TOP_K).collect();
            RunScore {
                inference_steps,
                evaluations: evals.len(),
                final_rate,
                final_step,
                best: top[0].1,
                top5_mean: top.iter().map(|e| e.1).sum::<f64>() / top.len() as f64,
                top5_steps: top.iter().map(|e| e.0).collect(),
            }
        })
        .collect()
}

/// Mean and population standard deviation (numpy's default `np.std`) of some values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation (divides by n).
    pub std: f64,
}

impl MeanStd {
    /// Of `values` (NaN for an empty slice).
    pub fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// The scores of several training seeds at one step count, aggregated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedSummary {
    /// Euler steps per policy call.
    pub inference_steps: usize,
    /// Training seeds aggregated (those with an evaluation at this step count).
    pub seeds: Vec<u64>,
    /// Top-5 mean over seeds: the papers' headline number.
    pub top5_mean: MeanStd,
    /// Final-checkpoint rate over seeds.
    pub final_rate: MeanStd,
    /// Best single evaluation over seeds.
    pub best: MeanStd,
}

/// Aggregates per-seed run scores by step count (sorted by step count).
pub fn summarize_seeds(runs: &[(u64, Vec<RunScore>)]) -> Vec<SeedSummary> {
    let mut steps: Vec<usize> = runs
        .iter()
        .flat_map(|(_, s)| s.iter().map(|r| r.inference_steps))
        .collect();
    steps.sort_unstable();
    steps.dedup();
    steps
        .into_iter()
        .map(|n| {
            let rows: Vec<(u64, &RunScore)> = runs
                .iter()
                .filter_map(|(seed, s)| {
                    s.iter()
                        .find(|r| r.inference_steps == n)
                        .map(|r| (*seed, r))
                })
                .collect();
            let pick = |f: fn(&RunScore) -> f64| {
                MeanStd::of(&rows.iter().map(|(_, r)| f(r)).collect::<Vec<_>>())
            };
            SeedSummary {
                inference_steps: n,
                seeds: rows.iter().map(|(s, _)| *s).collect(),
                top5_mean: pick(|r| r.top5_mean),
                final_rate: pick(|r| r.final_rate),
                best: pick(|r| r.best),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eval(step: usize, steps: Option<usize>, rate: f64) -> MetricsLine {
        MetricsLine {
            step,
            success_rate: Some(rate),
            eval_steps: steps,
            ..Default::default()
        }
    }

    #[test]
    fn top5_of_seven_evaluations() {
        let rates = [0.1, 0.9, 0.3, 0.8, 0.8, 0.2, 0.5];
        let mut lines: Vec<MetricsLine> = rates
            .iter()
            .enumerate()
            .map(|(i, &r)| eval(100 * (i + 1), Some(10), r))
            .collect();
        // A training line and an evaluation at another step count do not mix in.
        lines.push(MetricsLine {
            step: 50,
            loss: Some(1.0),
            ..Default::default()
        });
        lines.push(eval(700, Some(1), 0.05));
        let s = score_run(&lines, 1);
        assert_eq!(s.len(), 2);
        let (one, ten) = (&s[0], &s[1]);
        assert_eq!((one.inference_steps, one.evaluations), (1, 1));
        assert_eq!(
            (one.final_rate, one.best, one.top5_mean),
            (0.05, 0.05, 0.05)
        );
        assert_eq!(ten.evaluations, 7);
        assert_eq!((ten.final_step, ten.final_rate), (700, 0.5));
        assert_eq!(ten.best, 0.9);
        // 0.9 + 0.8 + 0.8 + 0.5 + 0.3 = 3.3
        assert!((ten.top5_mean - 0.66).abs() < 1e-12, "{}", ten.top5_mean);
        assert_eq!(ten.top5_steps, vec![200, 400, 500, 700, 300]);
    }

    #[test]
    fn fewer_than_five_evaluations_average_all_and_old_lines_use_the_default() {
        let lines = vec![eval(10, None, 0.2), eval(20, None, 0.6)];
        let s = score_run(&lines, 3);
        assert_eq!(s[0].inference_steps, 3);
        assert!((s[0].top5_mean - 0.4).abs() < 1e-12);
    }

    #[test]
    fn seeds_aggregate_with_population_std() {
        let run = |top: f64, fin: f64| {
            vec![RunScore {
                inference_steps: 10,
                evaluations: 5,
                final_rate: fin,
                final_step: 100,
                best: top,
                top5_mean: top,
                top5_steps: vec![],
            }]
        };
        let s = summarize_seeds(&[(0, run(0.6, 0.5)), (1, run(0.8, 0.7)), (2, run(1.0, 0.6))]);
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].seeds, vec![0, 1, 2]);
        assert!((s[0].top5_mean.mean - 0.8).abs() < 1e-12);
        // population std of {0.6, 0.8, 1.0} = sqrt(0.08 / 3)
        assert!((s[0].top5_mean.std - (0.08f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!((s[0].final_rate.mean - 0.6).abs() < 1e-12);
    }
}
