//! Pictures of a registration, shared by the CLI (`se3et register --render`, the `se3et eval`
//! report) and the Python package (`result.render`).
//!
//! [`render_registration`] draws a PNG of four square panels: the top row before alignment (the
//! clouds as given), the bottom row after (src moved by `ref_from_src`); the left column seen
//! along +z (a 3DMatch fragment's camera axis), the right column after turning the scene 90°
//! about x (seen from above). The ref cloud is orange, the src cloud blue (Okabe–Ito colours),
//! each shaded darker with depth; the correspondences, when drawn, join matched points in the
//! top row, green when they agree with the estimate and purple otherwise. Under the panels, a
//! strip holds the colour legend and the caption lines the caller gives ([`caption`]: method,
//! chosen hypothesis, fitness, and the errors against a ground truth when there is one), drawn
//! with the embedded DejaVu Sans. [`success_overlap_svg`] makes the evaluation report's plot as
//! SVG, whose labels the browser draws.

use std::path::Path;
use std::sync::OnceLock;

use nalgebra::{Isometry3, Rotation3, Vector3};
use plotters::prelude::*;
use plotters::style::FontStyle;
use se3et_registration::metrics::{rre_deg, rte_m};
use se3et_registration::pipeline::{CorrespondencePoints, RegistrationResult};
use serde::{Deserialize, Serialize};

/// The ref cloud's colour (Okabe–Ito orange).
const REF_RGB: (u8, u8, u8) = (230, 159, 0);
/// The src cloud's colour (Okabe–Ito blue).
const SRC_RGB: (u8, u8, u8) = (0, 114, 178);
/// A correspondence that agrees with the estimate (Okabe–Ito bluish green).
const AGREE_RGB: (u8, u8, u8) = (0, 158, 115);
/// One that does not (Okabe–Ito reddish purple: vermillion read as the ref cloud's orange).
const DISAGREE_RGB: (u8, u8, u8) = (204, 121, 167);

/// Settings of [`render_registration`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderConfig {
    /// Side of each of the four square panels, pixels (default 360).
    pub panel_px: u32,
    /// Side of a drawn point, pixels (default 2).
    pub point_px: u32,
    /// At most this many points drawn per cloud, evenly strided (default 40,000).
    pub max_points: usize,
    /// Draw the correspondences, when the result has them (default true).
    pub correspondences: bool,
    /// At most this many correspondences drawn, evenly strided (default 150).
    pub max_correspondences: usize,
    /// A correspondence agrees with the estimate when its residual under `ref_from_src` is
    /// below this, metres (default 0.1, the 3DMatch inlier radius).
    pub inlier_radius_m: f64,
    /// Draw the strip under the panels: the colour legend and the caption lines (default true).
    pub legend: bool,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            panel_px: 360,
            point_px: 2,
            max_points: 40_000,
            correspondences: true,
            max_correspondences: 150,
            inlier_radius_m: 0.1,
            legend: true,
        }
    }
}

/// Errors of the renderer.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// A cloud to draw has no points.
    #[error("cannot render: the {what} cloud is empty")]
    EmptyCloud {
        /// `"ref"` or `"src"`.
        what: &'static str,
    },
    /// A setting is out of range.
    #[error("invalid render setting: {0}")]
    InvalidConfig(String),
    /// Drawing or writing the image failed.
    #[error("{path}: cannot draw or write the image: {reason}")]
    Draw {
        /// The output file.
        path: String,
        /// The backend's message.
        reason: String,
    },
}

/// A point projected into a panel: pixel-space x, y and the depth along the view axis.
type Projected = (f64, f64, f64);

/// The two viewpoints, as rotations applied before dropping z.
fn views() -> [Rotation3<f64>; 2] {
    [
        Rotation3::identity(),
        Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
    ]
}

fn stride_sample(points: &[[f32; 3]], max: usize) -> impl Iterator<Item = &[f32; 3]> {
    let step = points.len().div_ceil(max.max(1)).max(1);
    points.iter().step_by(step)
}

fn to_vector(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

/// Maps view-space points into a square panel of `side` pixels with a uniform scale.
struct Fit {
    min: [f64; 2],
    scale: f64,
    offset: [f64; 2],
}

impl Fit {
    fn new(points: &[Vector3<f64>], side: u32) -> Self {
        let mut min = [f64::INFINITY; 2];
        let mut max = [f64::NEG_INFINITY; 2];
        for p in points {
            for axis in 0..2 {
                min[axis] = min[axis].min(p[axis]);
                max[axis] = max[axis].max(p[axis]);
            }
        }
        let extent = [max[0] - min[0], max[1] - min[1]];
        let usable = f64::from(side) * 0.92;
        let scale = usable / extent[0].max(extent[1]).max(1e-9);
        let offset = [
            (f64::from(side) - extent[0] * scale) / 2.0,
            (f64::from(side) - extent[1] * scale) / 2.0,
        ];
        Self { min, scale, offset }
    }

    fn project(&self, p: &Vector3<f64>) -> Projected {
        (
            self.offset[0] + (p.x - self.min[0]) * self.scale,
            self.offset[1] + (p.y - self.min[1]) * self.scale,
            p.z,
        )
    }
}

fn shade(rgb: (u8, u8, u8), t: f64) -> RGBColor {
    // Near points (t = 0) at full colour, the farthest at 55 %, so depth reads without lighting.
    let f = 1.0 - 0.45 * t.clamp(0.0, 1.0);
    let c = |v: u8| (f64::from(v) * f) as u8;
    RGBColor(c(rgb.0), c(rgb.1), c(rgb.2))
}

/// One panel's content in view space.
struct Panel {
    ref_points: Vec<Vector3<f64>>,
    src_points: Vec<Vector3<f64>>,
    /// Matched (ref, src) points, with whether they agree with the estimate.
    lines: Vec<(Vector3<f64>, Vector3<f64>, bool)>,
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel,
    config: &RenderConfig,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let all: Vec<Vector3<f64>> = panel
        .ref_points
        .iter()
        .chain(&panel.src_points)
        .copied()
        .collect();
    let fit = Fit::new(&all, config.panel_px);
    let (z_min, z_max) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.z), b.max(p.z))
        });
    let depth = |z: f64| (z - z_min) / (z_max - z_min).max(1e-9);
    // Painter's order: farthest first, so nearer points cover them; ties keep ref before src.
    let mut dots: Vec<(Projected, (u8, u8, u8))> = panel
        .ref_points
        .iter()
        .map(|p| (fit.project(p), REF_RGB))
        .chain(panel.src_points.iter().map(|p| (fit.project(p), SRC_RGB)))
        .collect();
    dots.sort_by(|a, b| b.0.2.total_cmp(&a.0.2));
    let size = config.point_px.max(1) as i32;
    for ((x, y, z), rgb) in dots {
        let (x, y) = (x as i32, y as i32);
        area.draw(&Rectangle::new(
            [(x, y), (x + size - 1, y + size - 1)],
            shade(rgb, depth(z)).filled(),
        ))?;
    }
    for (r, s, agree) in &panel.lines {
        let (a, b) = (fit.project(r), fit.project(s));
        let rgb = if *agree { AGREE_RGB } else { DISAGREE_RGB };
        area.draw(&PathElement::new(
            vec![(a.0 as i32, a.1 as i32), (b.0 as i32, b.1 as i32)],
            RGBColor(rgb.0, rgb.1, rgb.2).stroke_width(1),
        ))?;
    }
    let side = config.panel_px as i32;
    area.draw(&Rectangle::new(
        [(0, 0), (side - 1, side - 1)],
        RGBColor(200, 200, 200).stroke_width(1),
    ))
}

/// What a picture of an `auto` answer shows: "shows the `source` hypothesis, score ...".
#[must_use]
pub fn shows_hypothesis(source: &str, score: f64) -> String {
    format!("shows the {source} hypothesis, score {score:.3}")
}

/// The caption lines of a registration's picture: the method (for `auto`, which hypothesis the
/// picture shows and its score), fitness, inlier ratio and reliability, and with `ground_truth`
/// the rotation and translation errors against it.
#[must_use]
pub fn caption(result: &RegistrationResult, ground_truth: Option<&Isometry3<f64>>) -> Vec<String> {
    let shown = result
        .hypotheses
        .iter()
        .find(|h| h.chosen)
        .map_or(String::new(), |h| {
            format!(" ({})", shows_hypothesis(&h.source, h.score.score))
        });
    let mut lines = vec![format!(
        "{}{shown}: fitness {:.2}, inliers {:.0} % of {} matches, {}",
        result.method,
        result.fitness,
        100.0 * result.inlier_ratio,
        result.num_correspondences,
        if result.reliable {
            "reliable"
        } else {
            "not reliable"
        }
    )];
    if let Some(gt) = ground_truth {
        lines.push(format!(
            "against the ground truth: RRE {:.2}°, RTE {:.3} m",
            rre_deg(&result.ref_from_src, gt),
            rte_m(&result.ref_from_src, gt)
        ));
    }
    lines
}

/// A registration to draw: the two clouds as given, the estimate, the correspondences to draw
/// in the top row (if any) and the caption lines under the panels.
#[derive(Debug, Clone, Copy)]
pub struct Drawing<'a> {
    /// The reference cloud, `(N, 3)`.
    pub ref_points: &'a [[f32; 3]],
    /// The source cloud, `(M, 3)`, in its own frame.
    pub src_points: &'a [[f32; 3]],
    /// The estimate, `p_ref = ref_from_src · p_src`.
    pub ref_from_src: &'a Isometry3<f64>,
    /// Matched points, ref side in the ref frame and src side in the src frame.
    pub correspondences: Option<&'a CorrespondencePoints>,
    /// Text lines under the legend (e.g. [`caption`]).
    pub caption: &'a [String],
}

/// An image in memory: row-major RGB bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// `width · height · 3` bytes.
    pub pixels: Vec<u8>,
    /// Pixels.
    pub width: u32,
    /// Pixels.
    pub height: u32,
}

/// Draws `drawing` into a PNG at `path` (layout in the module docs): `2 · panel_px` pixels
/// wide, and as high plus the legend strip.
///
/// # Errors
/// As [`render_registration_rgb`], and [`RenderError::Draw`] when the file cannot be written.
pub fn render_registration(
    drawing: &Drawing<'_>,
    config: &RenderConfig,
    path: &Path,
) -> Result<(), RenderError> {
    let image = render_registration_rgb(drawing, config)?;
    let draw_error = |reason: String| RenderError::Draw {
        path: path.display().to_string(),
        reason,
    };
    let size = (image.width, image.height);
    let mut file = BitMapBackend::new(path, size);
    file.blit_bitmap((0, 0), size, &image.pixels)
        .map_err(|e| draw_error(e.to_string()))?;
    file.present().map_err(|e| draw_error(e.to_string()))
}

/// Whether the embedded font is registered with plotters (once per process).
fn font_ready() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_ok()
    })
}

/// Text size of the legend strip: readable at the default panel, never below 10 px.
fn font_px(config: &RenderConfig) -> u32 {
    (config.panel_px / 24).max(10)
}

/// Height of the legend strip for `lines` caption lines (0 without a legend).
fn strip_px(config: &RenderConfig, lines: usize) -> u32 {
    if config.legend {
        let lines = u32::try_from(lines).unwrap_or(u32::MAX).saturating_add(1);
        lines.saturating_mul(font_px(config) * 3 / 2) + font_px(config) / 2
    } else {
        0
    }
}

/// The legend (a swatch and a name per colour) and the caption lines, from the strip's top.
fn draw_strip<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    config: &RenderConfig,
    with_matches: bool,
    caption: &[String],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let px = font_px(config);
    let line_h = (px * 3 / 2) as i32;
    let style = ("sans-serif", px).into_font().color(&BLACK);
    let mut entries = vec![(REF_RGB, "ref"), (SRC_RGB, "src")];
    if with_matches {
        entries.extend([
            (AGREE_RGB, "match agrees with the estimate"),
            (DISAGREE_RGB, "match disagrees"),
        ]);
    }
    let mut x = (px / 2) as i32;
    let y = (px / 2) as i32;
    for ((r, g, b), name) in entries {
        let side = px as i32 * 3 / 4;
        let top = y + (px as i32 - side) / 2;
        area.draw(&Rectangle::new(
            [(x, top), (x + side, top + side)],
            RGBColor(r, g, b).filled(),
        ))?;
        x += side + (px / 3) as i32;
        area.draw_text(name, &style, (x, y))?;
        let (width, _) = area.estimate_text_size(name, &style)?;
        x += width as i32 + px as i32;
    }
    for (k, line) in caption.iter().enumerate() {
        let row = i32::try_from(k + 1).unwrap_or(i32::MAX);
        area.draw_text(line, &style, ((px / 2) as i32, y + row * line_h))?;
    }
    Ok(())
}

/// [`render_registration`] into memory.
///
/// # Errors
/// [`RenderError::EmptyCloud`] for an empty cloud, [`RenderError::InvalidConfig`] for a panel
/// size outside 16..=4096, [`RenderError::Draw`] when drawing fails.
pub fn render_registration_rgb(
    drawing: &Drawing<'_>,
    config: &RenderConfig,
) -> Result<Image, RenderError> {
    if drawing.ref_points.is_empty() {
        return Err(RenderError::EmptyCloud { what: "ref" });
    }
    if drawing.src_points.is_empty() {
        return Err(RenderError::EmptyCloud { what: "src" });
    }
    if !(16..=4096).contains(&config.panel_px) {
        return Err(RenderError::InvalidConfig(format!(
            "panel_px {} is outside 16..=4096",
            config.panel_px
        )));
    }
    let draw_error = |reason: String| RenderError::Draw {
        path: "image buffer".into(),
        reason,
    };
    let ref_from_src = drawing.ref_from_src;
    let place =
        |p: &Vector3<f64>| ref_from_src.transform_vector(p) + ref_from_src.translation.vector;
    let ref_world: Vec<Vector3<f64>> = stride_sample(drawing.ref_points, config.max_points)
        .map(to_vector)
        .collect();
    let src_world: Vec<Vector3<f64>> = stride_sample(drawing.src_points, config.max_points)
        .map(to_vector)
        .collect();
    let matches: Vec<(Vector3<f64>, Vector3<f64>, bool)> = match drawing.correspondences {
        Some(c) if config.correspondences => {
            let pairs: Vec<_> = c.ref_points.iter().zip(&c.src_points).collect();
            let step = pairs
                .len()
                .div_ceil(config.max_correspondences.max(1))
                .max(1);
            pairs
                .into_iter()
                .step_by(step)
                .map(|(r, s)| {
                    let (r, s) = (to_vector(r), to_vector(s));
                    let agree = (place(&s) - r).norm() < config.inlier_radius_m;
                    (r, s, agree)
                })
                .collect()
        }
        _ => Vec::new(),
    };

    let legend = config.legend && font_ready();
    let width = 2 * config.panel_px;
    let strip = if legend {
        strip_px(config, drawing.caption.len())
    } else {
        0
    };
    let height = width + strip;
    let mut pixels = vec![0u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_error(e.to_string()))?;
        let (panels, below) = root.split_vertically(width);
        let areas = panels.split_evenly((2, 2));
        for (row, aligned) in [false, true].into_iter().enumerate() {
            for (col, view) in views().iter().enumerate() {
                let panel = Panel {
                    ref_points: ref_world.iter().map(|p| view * p).collect(),
                    src_points: src_world
                        .iter()
                        .map(|p| view * if aligned { place(p) } else { *p })
                        .collect(),
                    lines: if aligned {
                        Vec::new()
                    } else {
                        matches
                            .iter()
                            .map(|(r, s, agree)| (view * r, view * s, *agree))
                            .collect()
                    },
                };
                draw_panel(&areas[row * 2 + col], &panel, config)
                    .map_err(|e| draw_error(e.to_string()))?;
            }
        }
        if legend {
            draw_strip(&below, config, !matches.is_empty(), drawing.caption)
                .map_err(|e| draw_error(e.to_string()))?;
        }
        root.present().map_err(|e| draw_error(e.to_string()))?;
    }
    Ok(Image {
        pixels,
        width,
        height,
    })
}

/// An SVG plot of success against overlap: one mark per trial (success at 1, failure at 0) and
/// the success rate per 0.1-wide overlap bin. `trials` are `(overlap ratio, success)`.
///
/// # Errors
/// [`RenderError::Draw`] when plotting fails.
pub fn success_overlap_svg(trials: &[(f64, bool)]) -> Result<String, RenderError> {
    let draw_error = |reason: String| RenderError::Draw {
        path: "success-against-overlap plot".into(),
        reason,
    };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (640, 360)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_error(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0f64..1.0f64, -0.05f64..1.05f64)
            .map_err(|e| draw_error(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("overlap ratio")
            .y_desc("success (trial) / success rate (bin)")
            .draw()
            .map_err(|e| draw_error(e.to_string()))?;
        let agree = RGBColor(AGREE_RGB.0, AGREE_RGB.1, AGREE_RGB.2);
        let disagree = RGBColor(DISAGREE_RGB.0, DISAGREE_RGB.1, DISAGREE_RGB.2);
        chart
            .draw_series(trials.iter().map(|&(overlap, success)| {
                let (y, colour) = if success {
                    (1.0, agree)
                } else {
                    (0.0, disagree)
                };
                Circle::new((overlap, y), 4, colour.mix(0.6).filled())
            }))
            .map_err(|e| draw_error(e.to_string()))?;
        let mut bins = [(0usize, 0usize); 10];
        for &(overlap, success) in trials {
            let bin = ((overlap * 10.0) as usize).min(9);
            bins[bin].0 += usize::from(success);
            bins[bin].1 += 1;
        }
        let rates: Vec<(f64, f64)> = bins
            .iter()
            .enumerate()
            .filter(|(_, (_, n))| *n > 0)
            .map(|(i, (hits, n))| (i as f64 / 10.0 + 0.05, *hits as f64 / *n as f64))
            .collect();
        let rate_colour = RGBColor(SRC_RGB.0, SRC_RGB.1, SRC_RGB.2);
        chart
            .draw_series(LineSeries::new(rates.clone(), rate_colour.stroke_width(2)))
            .map_err(|e| draw_error(e.to_string()))?;
        chart
            .draw_series(
                rates
                    .into_iter()
                    .map(|p| Circle::new(p, 5, rate_colour.filled())),
            )
            .map_err(|e| draw_error(e.to_string()))?;
        root.present().map_err(|e| draw_error(e.to_string()))?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(n: usize, z: f32) -> Vec<[f32; 3]> {
        (0..n * n)
            .map(|i| [(i % n) as f32 * 0.0625, (i / n) as f32 * 0.0625, z])
            .collect()
    }

    /// How many pixels of the panel (`row`, `col`) have exactly colour `rgb`.
    fn count(image: &Image, row: u32, col: u32, rgb: (u8, u8, u8)) -> usize {
        let half = image.width / 2;
        count_in(
            image,
            row * half..(row + 1) * half,
            col * half..(col + 1) * half,
            rgb,
        )
    }

    /// How many pixels in the rows `ys` and columns `xs` have exactly colour `rgb`.
    fn count_in(
        image: &Image,
        ys: std::ops::Range<u32>,
        xs: std::ops::Range<u32>,
        rgb: (u8, u8, u8),
    ) -> usize {
        let p = &image.pixels;
        ys.flat_map(|y| xs.clone().map(move |x| (y * image.width + x) as usize * 3))
            .filter(|&i| (p[i], p[i + 1], p[i + 2]) == rgb)
            .count()
    }

    fn drawing<'a>(
        ref_points: &'a [[f32; 3]],
        src_points: &'a [[f32; 3]],
        ref_from_src: &'a Isometry3<f64>,
    ) -> Drawing<'a> {
        Drawing {
            ref_points,
            src_points,
            ref_from_src,
            correspondences: None,
            caption: &[],
        }
    }

    #[test]
    fn aligned_src_covers_ref_after_and_not_before() {
        // Two copies of one plane (constant depth along the first view, so unshaded), src 2 m
        // off in x: before alignment both colours show side by side; after, src (drawn after
        // ref at equal depth) covers ref exactly.
        let ref_points = plane(20, 1.0);
        let src_points: Vec<[f32; 3]> = ref_points
            .iter()
            .map(|p| [p[0] + 2.0, p[1], p[2]])
            .collect();
        let ref_from_src = Isometry3::translation(-2.0, 0.0, 0.0);
        let config = RenderConfig {
            panel_px: 64,
            legend: false,
            ..RenderConfig::default()
        };
        let image =
            render_registration_rgb(&drawing(&ref_points, &src_points, &ref_from_src), &config)
                .unwrap();
        assert_eq!((image.width, image.height), (128, 128));
        let before_ref = count(&image, 0, 0, REF_RGB);
        let before_src = count(&image, 0, 0, SRC_RGB);
        assert!(
            before_ref > 50 && before_src > 50,
            "{before_ref} {before_src}"
        );
        assert_eq!(count(&image, 1, 0, REF_RGB), 0);
        assert!(count(&image, 1, 0, SRC_RGB) > 50);
        // A wrong estimate leaves ref visible after.
        let wrong = Isometry3::translation(-1.0, 0.0, 0.0);
        let image =
            render_registration_rgb(&drawing(&ref_points, &src_points, &wrong), &config).unwrap();
        assert!(count(&image, 1, 0, REF_RGB) > 50);
    }

    #[test]
    fn the_strip_holds_the_legend_and_one_row_of_text_per_caption_line() {
        let ref_points = plane(20, 1.0);
        let src_points = plane(20, 1.5);
        let shift = Isometry3::translation(0.0, 0.0, -0.5);
        let config = RenderConfig::default();
        let dark = |image: &Image, ys: std::ops::Range<u32>| {
            let p = &image.pixels;
            ys.flat_map(|y| (0..image.width).map(move |x| (y * image.width + x) as usize * 3))
                .filter(|&i| p[i] < 100 && p[i + 1] < 100 && p[i + 2] < 100)
                .count()
        };
        let bare =
            render_registration_rgb(&drawing(&ref_points, &src_points, &shift), &config).unwrap();
        let lines = [
            "first line".to_string(),
            "RRE 1.00°, RTE 0.010 m".to_string(),
        ];
        let captioned = render_registration_rgb(
            &Drawing {
                caption: &lines,
                ..drawing(&ref_points, &src_points, &shift)
            },
            &config,
        )
        .unwrap();
        let side = 2 * config.panel_px;
        let line_h = font_px(&config) * 3 / 2;
        assert_eq!(bare.height, side + strip_px(&config, 0));
        assert_eq!(captioned.height, bare.height + 2 * line_h);
        // The legend row: the two cloud swatches, the names in dark text; no match swatches
        // when no correspondences are drawn.
        let legend = side..side + line_h;
        assert!(count_in(&bare, legend.clone(), 0..side, REF_RGB) > 20);
        assert!(count_in(&bare, legend.clone(), 0..side, SRC_RGB) > 20);
        assert_eq!(count_in(&bare, legend.clone(), 0..side, AGREE_RGB), 0);
        assert!(dark(&bare, legend) > 10);
        // Each caption line's row has text.
        for k in 1..=2 {
            let row = side + k * line_h..side + (k + 1) * line_h;
            assert!(dark(&captioned, row) > 10, "caption line {k} is blank");
        }
    }

    #[test]
    fn renders_four_panels_and_refuses_empty_clouds() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pair.png");
        let ref_points = plane(20, 1.0);
        let src_points = plane(20, 1.5);
        let shift = Isometry3::translation(0.0, 0.0, -0.5);
        let matches = CorrespondencePoints {
            ref_points: ref_points[..10].to_vec(),
            src_points: src_points[..10].to_vec(),
        };
        let config = RenderConfig {
            panel_px: 64,
            ..RenderConfig::default()
        };
        let with_matches = Drawing {
            correspondences: Some(&matches),
            ..drawing(&ref_points, &src_points, &shift)
        };
        render_registration(&with_matches, &config, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // The IHDR chunk holds width and height (big-endian) at bytes 16..24.
        assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 128);
        assert_eq!(
            u32::from_be_bytes(bytes[20..24].try_into().unwrap()),
            128 + strip_px(&config, 0)
        );
        let empty = render_registration(&drawing(&[], &src_points, &shift), &config, &path);
        assert!(matches!(
            empty,
            Err(RenderError::EmptyCloud { what: "ref" })
        ));
        let tiny = RenderConfig {
            panel_px: 0,
            ..config
        };
        assert!(matches!(
            render_registration(&drawing(&ref_points, &src_points, &shift), &tiny, &path),
            Err(RenderError::InvalidConfig(_))
        ));
    }

    #[test]
    fn the_caption_names_the_chosen_hypothesis_and_the_errors() {
        let gt = Isometry3::translation(0.0, 0.0, 0.1);
        let result = RegistrationResult {
            ref_from_src: Isometry3::identity(),
            method: "auto".into(),
            num_correspondences: 40,
            inlier_ratio: 0.25,
            timings_ms: std::collections::BTreeMap::new(),
            reliable: true,
            warnings: Vec::new(),
            fitness: 0.5,
            inlier_rmse_m: 0.01,
            voxel_size_m: 0.025,
            voxel_size_source: se3et_registration::pipeline::VoxelSource::Auto,
            scale_factor: 1.0,
            plausibility: None,
            correspondences: None,
            hypotheses: Vec::new(),
        };
        let lines = caption(&result, Some(&gt));
        assert_eq!(lines.len(), 2);
        assert_eq!(
            lines[0],
            "auto: fitness 0.50, inliers 25 % of 40 matches, reliable"
        );
        assert_eq!(lines[1], "against the ground truth: RRE 0.00°, RTE 0.100 m");
        assert_eq!(caption(&result, None).len(), 1);
    }

    #[test]
    fn success_plot_has_one_mark_per_trial_and_the_axis_labels() {
        let trials = [(0.15, false), (0.35, true), (0.38, false), (0.72, true)];
        let svg = success_overlap_svg(&trials).unwrap();
        assert!(svg.starts_with("<svg"));
        assert!(svg.contains("overlap ratio"));
        // 4 trial marks + 3 bin marks (bins 0.1, 0.3, 0.7).
        assert_eq!(svg.matches("<circle").count(), 7, "{svg}");
    }
}
