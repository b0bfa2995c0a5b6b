//! `RUN_DIR/curves.png`: the training loss (raw and a running mean) with the validation losses
//! on the left, the validation IR, FMR, RR and PIR on the right, over steps. Text is drawn with
//! the embedded DejaVu Sans, so no system fonts are needed.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::error::{Result, TrainError};
use crate::log::LogRecord;

/// The plot file of a run directory.
pub const PLOT_FILE: &str = "curves.png";

/// Steps in the running mean of the training loss.
const RUNNING_MEAN_STEPS: usize = 25;

/// One panel: its caption, axes over steps `0..x_max` and `y`, and the step-labelled mesh.
fn panel<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    caption: &str,
    y_label_width: u32,
    (x_max, y): (f64, std::ops::Range<f64>),
) -> std::result::Result<
    ChartContext<
        'a,
        BitMapBackend<'b>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    String,
> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(y_label_width)
        .build_cartesian_2d(0.0..x_max, y)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("step")
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(chart)
}

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // A font that does not parse only loses the labels; the curves are still drawn.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

type Series = Vec<(f64, f64)>;

fn running_mean(points: &Series, window: usize) -> Series {
    let mut sum = 0.0;
    points
        .iter()
        .enumerate()
        .map(|(k, &(x, y))| {
            sum += y;
            if k >= window {
                sum -= points[k - window].1;
            }
            (x, sum / (k + 1).min(window) as f64)
        })
        .collect()
}

fn bounds(series: &[&Series]) -> (f64, f64) {
    let (lo, hi) = series
        .iter()
        .flat_map(|s| s.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 {
        (lo - 0.5, hi + 0.5)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

/// Draws the curves of `records` into `path` (through a temporary file and a rename).
///
/// # Errors
/// [`TrainError::Plot`] naming the file when drawing or encoding fails, [`TrainError::Io`].
pub fn draw(path: &Path, records: &[LogRecord], total_steps: usize) -> Result<()> {
    register_font();
    let tmp = path.with_extension("tmp.png");
    draw_into(&tmp, records, total_steps).map_err(|message| TrainError::Plot {
        path: path.to_path_buf(),
        message,
    })?;
    std::fs::rename(&tmp, path).map_err(crate::error::io_error(path))
}

fn draw_into(
    path: &Path,
    records: &[LogRecord],
    total_steps: usize,
) -> std::result::Result<(), String> {
    let mut train = Series::new();
    let mut val: std::collections::BTreeMap<&str, [Series; 5]> = Default::default();
    for r in records {
        match r {
            LogRecord::Step(s) => train.push((s.step as f64, s.loss)),
            LogRecord::Validation(v) => {
                let entry = val.entry(v.set.as_str()).or_default();
                let x = v.step as f64;
                let m = &v.metrics;
                for (series, y) in entry.iter_mut().zip([m.loss, m.ir, m.fmr, m.rr, m.pir]) {
                    series.push((x, y));
                }
            }
        }
    }
    let mean = running_mean(&train, RUNNING_MEAN_STEPS);
    let x_max = total_steps.max(1) as f64;

    let root = BitMapBackend::new(path, (1400, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let (left, right) = root.split_horizontally(700);

    let mut loss_series: Vec<&Series> = vec![&train];
    loss_series.extend(val.values().map(|s| &s[0]));
    let (lo, hi) = bounds(&loss_series);
    let mut chart = panel(&left, "loss", 56, (x_max, lo..hi))?;
    chart
        .draw_series(LineSeries::new(train.iter().copied(), BLUE.mix(0.25)))
        .map_err(|e| e.to_string())?
        .label("train")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.mix(0.25)));
    chart
        .draw_series(LineSeries::new(mean.iter().copied(), BLUE.stroke_width(2)))
        .map_err(|e| e.to_string())?
        .label(format!("train, mean of {RUNNING_MEAN_STEPS}"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    for ((set, s), color) in val.iter().zip([RED, MAGENTA]) {
        chart
            .draw_series(LineSeries::new(s[0].iter().copied(), color.stroke_width(2)).point_size(3))
            .map_err(|e| e.to_string())?
            .label(format!("validation ({set})"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())?;

    let mut chart = panel(&right, "validation", 48, (x_max, 0.0..1.0))?;
    let colors = [BLUE, GREEN, RED, BLACK];
    for (set, s) in &val {
        let dim = if *set == "synthetic" { 1.0 } else { 0.45 };
        for ((name, series), color) in ["IR", "FMR", "RR", "PIR"].iter().zip(&s[1..]).zip(colors) {
            let style = color.mix(dim).stroke_width(2);
            chart
                .draw_series(LineSeries::new(series.iter().copied(), style).point_size(3))
                .map_err(|e| e.to_string())?
                .label(format!("{name} ({set})"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_mean_averages_the_last_window() {
        let points: Series = (0..5).map(|k| (k as f64, k as f64)).collect();
        let mean = running_mean(&points, 2);
        let ys: Vec<f64> = mean.iter().map(|p| p.1).collect();
        assert_eq!(ys, vec![0.0, 0.5, 1.5, 2.5, 3.5]);
    }
}
