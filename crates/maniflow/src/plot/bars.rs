//! Grouped bar charts with interval whiskers: one group per task (or setup), one coloured bar
//! per series in it (a step count, an objective), e.g. the success rates and their 95% Wilson
//! intervals of a multi-task `maniflow eval`. A chart is plain data (`serde`), so the scripts
//! that make tables hand theirs to `maniflow plot bars` as JSON.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::canvas::{Canvas, Rgb, CHAR_H};
use crate::error::{Error, Result};

/// One bar: its group (x-axis label), its series (legend entry and colour), its height and
/// an optional interval drawn as a whisker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bar {
    /// Group the bar sits in, written under the x axis (e.g. `button-press`).
    pub group: String,
    /// Series the bar belongs to, in the legend (e.g. `1 step`); empty for a single series.
    #[serde(default)]
    pub series: String,
    /// Height of the bar (a fraction in `[0, 1]` when the chart is in percent).
    pub value: f64,
    /// Lower end of the interval, if any.
    #[serde(default)]
    pub lo: Option<f64>,
    /// Upper end of the interval, if any.
    #[serde(default)]
    pub hi: Option<f64>,
}

/// A grouped bar chart. Groups and series appear in the order of their first bar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BarChart {
    /// Title written above the plot.
    #[serde(default)]
    pub title: String,
    /// Label of the y axis, written above it.
    #[serde(default)]
    pub y_label: String,
    /// Values are fractions shown as percentages on a fixed 0-100% axis.
    #[serde(default)]
    pub percent: bool,
    /// The bars.
    pub bars: Vec<Bar>,
}

/// Series colours (matplotlib's `tab10`); an eleventh series reuses the first colour.
const PALETTE: [Rgb; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];
const BAR_W: i64 = 28;
const GAP: i64 = 24;
const LEFT: i64 = 70;
const RIGHT: i64 = 20;
const TOP: i64 = 50;
const PLOT_H: i64 = 260;
const BOTTOM: i64 = 40;

impl BarChart {
    /// Checks that every value can be drawn: at least one bar, finite values, intervals with
    /// `lo <= value <= hi`, fractions within `[0, 1]` in a percent chart.
    pub fn validate(&self) -> Result<()> {
        let err = |field: String, reason: String| Err(Error::Chart { field, reason });
        if self.bars.is_empty() {
            return err(
                "bars".into(),
                "no bars to draw (expected at least one)".into(),
            );
        }
        for (i, b) in self.bars.iter().enumerate() {
            for (name, v) in [("value", Some(b.value)), ("lo", b.lo), ("hi", b.hi)] {
                let Some(v) = v else { continue };
                if !v.is_finite() {
                    return err(format!("bars[{i}].{name}"), format!("{v} is not finite"));
                }
                if self.percent && !(0.0..=1.0).contains(&v) {
                    return err(
                        format!("bars[{i}].{name}"),
                        format!("{v} is outside [0, 1] in a percent chart (give fractions)"),
                    );
                }
            }
            if b.lo.is_some_and(|lo| lo > b.value + 1e-9) {
                return err(
                    format!("bars[{i}].lo"),
                    format!("{} is above the value {}", b.lo.unwrap(), b.value),
                );
            }
            if b.hi.is_some_and(|hi| hi < b.value - 1e-9) {
                return err(
                    format!("bars[{i}].hi"),
                    format!("{} is below the value {}", b.hi.unwrap(), b.value),
                );
            }
        }
        Ok(())
    }

    fn groups(&self) -> Vec<&str> {
        first_seen(self.bars.iter().map(|b| b.group.as_str()))
    }

    fn series(&self) -> Vec<&str> {
        first_seen(self.bars.iter().map(|b| b.series.as_str()))
    }

    /// The chart drawn on a canvas sized to fit its groups and labels.
    pub fn render(&self) -> Result<Canvas> {
        self.validate()?;
        let (groups, series) = (self.groups(), self.series());
        // Each group is as wide as its bars or its label, whichever is wider.
        let widths: Vec<i64> = groups
            .iter()
            .map(|g| {
                let n = self.bars.iter().filter(|b| b.group == *g).count() as i64;
                (n * (BAR_W + 2)).max(Canvas::text_width(g)) + GAP
            })
            .collect();
        let legend_w: i64 = series
            .iter()
            .map(|s| Canvas::text_width(s) + 40)
            .sum::<i64>();
        let title_w = Canvas::text_width(&self.title) + 20;
        let plot_w = widths.iter().sum::<i64>().max(legend_w).max(title_w);
        let (width, height) = (LEFT + plot_w + RIGHT, TOP + PLOT_H + BOTTOM);
        let mut c = Canvas::new(width as usize, height as usize);
        let (x0, x1, y0, y1) = (LEFT, LEFT + plot_w, TOP, TOP + PLOT_H);
        let top_value = if self.percent {
            1.0
        } else {
            let m = self
                .bars
                .iter()
                .map(|b| b.hi.unwrap_or(b.value).max(b.value))
                .fold(0.0, f64::max);
            if m > 0.0 {
                nice_ceiling(m * 1.05)
            } else {
                1.0
            }
        };
        let bottom_value = self
            .bars
            .iter()
            .map(|b| b.lo.unwrap_or(b.value).min(b.value))
            .fold(0.0, f64::min);
        let py =
            |v: f64| y1 - ((v - bottom_value) / (top_value - bottom_value) * PLOT_H as f64) as i64;
        let gray = [60, 60, 60];
        // Grid and y ticks.
        for k in 0..=4 {
            let v = bottom_value + (top_value - bottom_value) * k as f64 / 4.0;
            let y = py(v);
            c.line((x0, y), (x1, y), [225, 225, 225]);
            let label = if self.percent {
                format!("{:.0}%", 100.0 * v)
            } else {
                compact(v)
            };
            c.text(
                x0 - 8 - Canvas::text_width(&label),
                y - CHAR_H / 2,
                &label,
                gray,
            );
        }
        c.text(8, TOP - 2 * CHAR_H - 4, &self.y_label, gray);
        c.text(x0, 8, &self.title, [0, 0, 0]);
        // Legend, right of the y label.
        let mut lx = x1 - legend_w;
        if series.len() > 1 || series.first().is_some_and(|s| !s.is_empty()) {
            for (j, s) in series.iter().enumerate() {
                let color = PALETTE[j % PALETTE.len()];
                c.fill((lx, TOP - 22), (lx + 20, TOP - 14), color);
                c.text(lx + 26, TOP - 23, s, color);
                lx += Canvas::text_width(s) + 40;
            }
        }
        // Bars, whiskers and values.
        let mut gx = x0 + GAP / 2;
        for (g, w) in groups.iter().zip(&widths) {
            let in_group: Vec<&Bar> = self.bars.iter().filter(|b| b.group == *g).collect();
            let bars_w = in_group.len() as i64 * (BAR_W + 2);
            let mut bx = gx + (w - GAP - bars_w) / 2;
            for b in in_group {
                let j = series.iter().position(|s| *s == b.series).unwrap_or(0);
                let color = PALETTE[j % PALETTE.len()];
                let (top, zero) = (py(b.value), py(0.0));
                c.fill((bx, top.min(zero)), (bx + BAR_W - 1, top.max(zero)), color);
                let mid = bx + BAR_W / 2;
                if let (Some(lo), Some(hi)) = (b.lo.or(Some(b.value)), b.hi.or(Some(b.value))) {
                    if b.lo.is_some() || b.hi.is_some() {
                        let (ylo, yhi) = (py(lo), py(hi));
                        for dx in [-1, 0] {
                            c.line((mid + dx, ylo), (mid + dx, yhi), [0, 0, 0]);
                        }
                        c.line((mid - 5, ylo), (mid + 4, ylo), [0, 0, 0]);
                        c.line((mid - 5, yhi), (mid + 4, yhi), [0, 0, 0]);
                    }
                }
                let label = if self.percent {
                    format!("{:.0}", 100.0 * b.value)
                } else {
                    compact(b.value)
                };
                let above = py(b.hi.unwrap_or(b.value).max(b.value)) - CHAR_H - 3;
                c.text(
                    mid - Canvas::text_width(&label) / 2,
                    above.max(TOP),
                    &label,
                    gray,
                );
                bx += BAR_W + 2;
            }
            c.text(gx + (w - GAP - Canvas::text_width(g)) / 2, y1 + 10, g, gray);
            gx += w;
        }
        c.line((x0, y0), (x0, y1), [0, 0, 0]);
        c.line((x0, py(0.0)), (x1, py(0.0)), [0, 0, 0]);
        Ok(c)
    }

    /// Renders the chart and writes it as a PNG file, atomically.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        self.render()?.write_png(path)
    }
}

fn first_seen<'a>(items: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for s in items {
        if !out.contains(&s) {
            out.push(s);
        }
    }
    out
}

/// The smallest of 1, 2, 2.5, 5 times a power of ten that is at least `v` (`v > 0`).
fn nice_ceiling(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|&c| c >= v)
        .unwrap_or(10.0 * p)
}

/// A number in at most about four characters.
fn compact(v: f64) -> String {
    let a = v.abs();
    if a >= 100.0 || a == 0.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 0.01 {
        format!("{v:.2}")
    } else {
        format!("{v:.0e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bar(group: &str, series: &str, value: f64, ci: Option<(f64, f64)>) -> Bar {
        Bar {
            group: group.into(),
            series: series.into(),
            value,
            lo: ci.map(|c| c.0),
            hi: ci.map(|c| c.1),
        }
    }

    fn chart(bars: Vec<Bar>) -> BarChart {
        BarChart {
            title: "success".into(),
            y_label: "success rate".into(),
            percent: true,
            bars,
        }
    }

    /// The x positions on row `y` that have `color`.
    fn colored_columns(c: &Canvas, y: i64, color: Rgb) -> Vec<i64> {
        (0..c.width() as i64)
            .filter(|&x| c.get(x, y) == Some(color))
            .collect()
    }

    #[test]
    fn bars_are_as_tall_as_their_values() {
        let ch = chart(vec![
            bar("push", "1 step", 0.5, Some((0.3, 0.7))),
            bar("push", "10 steps", 1.0, None),
            bar("avoid", "1 step", 0.25, None),
        ]);
        let c = ch.render().unwrap();
        let (y1, blue, orange) = (TOP + PLOT_H, PALETTE[0], PALETTE[1]);
        // Blue (series 1) at 50% and 25%: two columns of BAR_W pixels each, just above the axis
        // (the first bar's whisker spans 30-70% only).
        let blue_cols = colored_columns(&c, y1 - 2, blue);
        assert_eq!(blue_cols.len() as i64, 2 * BAR_W, "blue columns");
        // The 50% bar's top is half the plot height above the axis; the 25% one's a quarter.
        let first = blue_cols[0] + 2;
        let height = |x: i64, color: Rgb| {
            (1..=PLOT_H)
                .take_while(|d| c.get(x, y1 - d) == Some(color))
                .count() as i64
        };
        assert!(
            (height(first, blue) - PLOT_H / 2).abs() <= 1,
            "{}",
            height(first, blue)
        );
        let last = *blue_cols.last().unwrap();
        assert!((height(last, blue) - PLOT_H / 4).abs() <= 1);
        let orange_col = colored_columns(&c, y1 - 2, orange)[0];
        assert!((height(orange_col, orange) - PLOT_H).abs() <= 1);
        // The whisker of the first bar reaches 70%.
        let whisker_top = y1 - (0.7 * PLOT_H as f64) as i64;
        let mid = blue_cols[0] + BAR_W / 2;
        assert_eq!(c.get(mid, whisker_top), Some([0, 0, 0]));
        assert_eq!(c.get(mid, whisker_top - 3), Some([255, 255, 255]));
    }

    #[test]
    fn bad_values_name_their_field() {
        let e = chart(vec![]).validate().unwrap_err().to_string();
        assert!(e.contains("`bars`"), "{e}");
        let e = chart(vec![bar("a", "", f64::NAN, None)])
            .validate()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bars[0].value") && e.contains("not finite"),
            "{e}"
        );
        let e = chart(vec![
            bar("a", "", 0.5, None),
            bar("b", "", 0.5, Some((0.6, 0.9))),
        ])
        .validate()
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("bars[1].lo") && e.contains("above the value"),
            "{e}"
        );
        let e = chart(vec![bar("a", "", 50.0, None)])
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("outside [0, 1]"), "{e}");
        let mut raw = chart(vec![bar("a", "", 5.0, Some((1.0, 7.0)))]);
        raw.percent = false;
        raw.validate().unwrap();
        let json = r#"{"bars": [{"group": "a", "value": 1, "high": 2}]}"#;
        let e = serde_json::from_str::<BarChart>(json)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `high`"), "{e}");
    }

    #[test]
    fn axis_ceilings_are_round() {
        assert_eq!(nice_ceiling(0.7), 1.0);
        assert_eq!(nice_ceiling(1.3), 2.0);
        assert_eq!(nice_ceiling(23.0), 25.0);
        assert_eq!(nice_ceiling(260.0), 500.0);
        assert_eq!(compact(0.0), "0");
        assert_eq!(compact(12.34), "12.3");
        assert_eq!(compact(0.123), "0.12");
    }
}
