//! Dependency-light PNG charts a person opens without a notebook: the training curves written
//! next to `metrics.jsonl` (`loss.png`) and bar charts with intervals (a multi-task evaluation,
//! the tables of `scripts/`). Everything is drawn on a small raster [`canvas::Canvas`] with a
//! built-in 3x5 pixel font, so no plotting or font crate enters the build.

pub mod bars;
pub mod canvas;
pub mod losses;

pub use bars::{Bar, BarChart};
pub use losses::plot_losses;
