//! The training plot written next to `metrics.jsonl` (`loss.png`): loss curves on a log scale
//! and the periodic closed-loop success rates on a linear one.

use std::path::Path;

use super::canvas::Canvas;
use crate::error::Result;
use crate::train::metrics::MetricsLine;

const W: usize = 900;
const H: usize = 520;
const LEFT: usize = 90;
const RIGHT: usize = 50;
const TOP: usize = 20;
const BOTTOM: usize = 50;

/// Success-rate markers and their right-hand axis.
fn draw_success(
    canvas: &mut Canvas,
    lines: &[MetricsLine],
    px: &dyn Fn(f64) -> i64,
    legend_row: usize,
) {
    const COLORS: [[u8; 3]; 3] = [[44, 160, 44], [148, 103, 189], [140, 86, 75]];
    let mut steps: Vec<usize> = lines
        .iter()
        .filter(|l| l.success_rate.is_some())
        .map(|l| l.eval_steps.unwrap_or(0))
        .collect();
    steps.sort_unstable();
    steps.dedup();
    if steps.is_empty() {
        return;
    }
    let (x1, y0, y1) = ((W - RIGHT) as i64, TOP as i64, (H - BOTTOM) as i64);
    let py = |r: f64| y1 - (r.clamp(0.0, 1.0) * (y1 - y0) as f64) as i64;
    for k in 0..=4 {
        let r = k as f64 / 4.0;
        canvas.text(
            x1 + 6,
            py(r) - 5,
            &format!("{}%", (100.0 * r) as i64),
            [44, 120, 44],
        );
    }
    for (j, &n) in steps.iter().enumerate() {
        let color = COLORS[j % COLORS.len()];
        let pts: Vec<(i64, i64)> = lines
            .iter()
            .filter(|l| l.eval_steps.unwrap_or(0) == n)
            .filter_map(|l| l.success_rate.map(|r| (px(l.step as f64), py(r))))
            .collect();
        for w in pts.windows(2) {
            canvas.line(w[0], w[1], color);
        }
        for &(x, y) in &pts {
            for d in -3..=3 {
                canvas.line((x - 3, y + d), (x + 3, y + d), color);
            }
        }
        let ly = y0 + 10 + 16 * (legend_row + j) as i64;
        canvas.line((x1 - 110, ly + 4), (x1 - 85, ly + 4), color);
        canvas.line((x1 - 110, ly + 5), (x1 - 85, ly + 5), color);
        let label = if n == 0 {
            "success".to_string()
        } else {
            format!("success {n}")
        };
        canvas.text(x1 - 78, ly, &label, color);
    }
}

/// Renders the total loss and each loss part the objective names (`loss_<part>`, lines) and
/// val_loss (dots) against step on a log scale, and closed-loop success rates (squares, one
/// colour per Euler step count) on a linear 0-100% scale labelled on the right.
pub fn plot_losses(lines: &[MetricsLine], path: &Path) -> Result<()> {
    const PART_COLORS: [[u8; 3]; 5] = [
        [31, 119, 180],
        [255, 127, 14],
        [148, 103, 189],
        [140, 86, 75],
        [23, 190, 207],
    ];
    let mut part_names: Vec<&str> = Vec::new();
    for l in lines {
        for k in l.parts.keys() {
            if !part_names.contains(&k.as_str()) {
                part_names.push(k);
            }
        }
    }
    type Series = (String, [u8; 3], Box<dyn Fn(&MetricsLine) -> Option<f64>>);
    let mut series: Vec<Series> = vec![("loss".into(), [20, 20, 20], Box::new(|l| l.loss))];
    for (i, name) in part_names.iter().enumerate() {
        let key = name.to_string();
        series.push((
            name.trim_start_matches("loss_").to_string(),
            PART_COLORS[i % PART_COLORS.len()],
            Box::new(move |l| l.parts.get(&key).copied()),
        ));
    }
    series.push(("val".into(), [214, 39, 40], Box::new(|l| l.val_loss)));
    let points: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|(_, _, f)| {
            lines
                .iter()
                .filter_map(|l| {
                    f(l).filter(|v| v.is_finite() && *v > 0.0)
                        .map(|v| (l.step as f64, v.log10()))
                })
                .collect()
        })
        .collect();
    let all: Vec<&(f64, f64)> = points.iter().flatten().collect();
    let mut canvas = Canvas::new(W, H);
    let (x0, x1) = (LEFT as i64, (W - RIGHT) as i64);
    let (y0, y1) = (TOP as i64, (H - BOTTOM) as i64);
    if !all.is_empty() {
        let xmax = all.iter().map(|p| p.0).fold(1.0, f64::max);
        let (mut ymin, mut ymax) = all
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1), b.max(p.1))
            });
        if ymax - ymin < 0.1 {
            ymin -= 0.05;
            ymax += 0.05;
        }
        let px = |x: f64| x0 + ((x / xmax) * (x1 - x0) as f64) as i64;
        let py = |y: f64| y1 - (((y - ymin) / (ymax - ymin)) * (y1 - y0) as f64) as i64;
        for k in 0..=4 {
            let fy = ymin + (ymax - ymin) * k as f64 / 4.0;
            let y = py(fy);
            canvas.line((x0, y), (x1, y), [225, 225, 225]);
            canvas.text(4, y - 5, &format!("{:.2e}", 10f64.powf(fy)), [60, 60, 60]);
            let fx = xmax * k as f64 / 4.0;
            let x = px(fx);
            canvas.line((x, y0), (x, y1), [235, 235, 235]);
            canvas.text(
                x - 10,
                y1 + 10,
                &format!("{}", fx.round() as i64),
                [60, 60, 60],
            );
        }
        canvas.text((x0 + x1) / 2 - 16, y1 + 30, "step", [60, 60, 60]);
        for (i, ((name, color, _), pts)) in series.iter().zip(&points).enumerate() {
            if name == "val" {
                for &(x, y) in pts {
                    for d in -2..=2 {
                        canvas.line((px(x) - 2, py(y) + d), (px(x) + 2, py(y) + d), *color);
                    }
                }
            } else {
                for w in pts.windows(2) {
                    canvas.line((px(w[0].0), py(w[0].1)), (px(w[1].0), py(w[1].1)), *color);
                }
            }
            let ly = y0 + 10 + 16 * i as i64;
            canvas.line((x1 - 110, ly + 4), (x1 - 85, ly + 4), *color);
            canvas.line((x1 - 110, ly + 5), (x1 - 85, ly + 5), *color);
            canvas.text(x1 - 78, ly, name, *color);
        }
        draw_success(&mut canvas, lines, &px, series.len());
    }
    canvas.line((x0, y0), (x0, y1), [0, 0, 0]);
    canvas.line((x0, y1), (x1, y1), [0, 0, 0]);
    canvas.write_png(path)
}
