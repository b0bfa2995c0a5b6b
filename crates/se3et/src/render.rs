//! Pictures of a registration, shared by the CLI (`se3et register --render`, the `se3et eval`
//! report) and the Python package (`result.render`).
//!
//! [`render_registration`] draws a PNG of four square panels: the top row before alignment (the
//! clouds as given), the bottom row after (src moved by `ref_from_src`); the left column seen
//! along +z (a 3DMatch fragment's camera axis), the right column after turning the scene 90°
//! about x (seen from above). The ref cloud is orange, the src cloud blue (Okabe–Ito colours),
//! each shaded darker with depth; the correspondences, when drawn, join matched points in the
//! top row, green when they agree with the estimate and purple otherwise. The PNG has no text
//! (no font is bundled); [`success_overlap_svg`] makes the evaluation report's plot as SVG,
//! whose labels the browser draws.

use std::path::Path;

use nalgebra::{Isometry3, Rotation3, Vector3};
use plotters::prelude::*;
use se3et_registration::pipeline::CorrespondencePoints;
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

/// Draws the registration of `src_points` onto `ref_points` by `ref_from_src` into a PNG at
/// `path` (layout in the module docs), `2 · panel_px` pixels square.
///
/// # Errors
/// As [`render_registration_rgb`], and [`RenderError::Draw`] when the file cannot be written.
pub fn render_registration(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    ref_from_src: &Isometry3<f64>,
    correspondences: Option<&CorrespondencePoints>,
    config: &RenderConfig,
    path: &Path,
) -> Result<(), RenderError> {
    let (pixels, side) = render_registration_rgb(
        ref_points,
        src_points,
        ref_from_src,
        correspondences,
        config,
    )?;
    let draw_error = |reason: String| RenderError::Draw {
        path: path.display().to_string(),
        reason,
    };
    let mut file = BitMapBackend::new(path, (side, side));
    file.blit_bitmap((0, 0), (side, side), &pixels)
        .map_err(|e| draw_error(e.to_string()))?;
    file.present().map_err(|e| draw_error(e.to_string()))
}

/// [`render_registration`] into memory: row-major RGB bytes of a square image, and its side in
/// pixels.
///
/// # Errors
/// [`RenderError::EmptyCloud`] for an empty cloud, [`RenderError::InvalidConfig`] for a panel
/// size outside 16..=4096, [`RenderError::Draw`] when drawing fails.
pub fn render_registration_rgb(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    ref_from_src: &Isometry3<f64>,
    correspondences: Option<&CorrespondencePoints>,
    config: &RenderConfig,
) -> Result<(Vec<u8>, u32), RenderError> {
    if ref_points.is_empty() {
        return Err(RenderError::EmptyCloud { what: "ref" });
    }
    if src_points.is_empty() {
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
    let place =
        |p: &Vector3<f64>| ref_from_src.transform_vector(p) + ref_from_src.translation.vector;
    let ref_world: Vec<Vector3<f64>> = stride_sample(ref_points, config.max_points)
        .map(to_vector)
        .collect();
    let src_world: Vec<Vector3<f64>> = stride_sample(src_points, config.max_points)
        .map(to_vector)
        .collect();
    let matches: Vec<(Vector3<f64>, Vector3<f64>, bool)> = match correspondences {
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

    let side = 2 * config.panel_px;
    let mut pixels = vec![0u8; (side * side * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (side, side)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_error(e.to_string()))?;
        let areas = root.split_evenly((2, 2));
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
        root.present().map_err(|e| draw_error(e.to_string()))?;
    }
    Ok((pixels, side))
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

    /// How many pixels of the quadrant (`row`, `col`) have exactly colour `rgb`.
    fn count(pixels: &[u8], side: u32, row: u32, col: u32, rgb: (u8, u8, u8)) -> usize {
        let half = side / 2;
        (row * half..(row + 1) * half)
            .flat_map(|y| (col * half..(col + 1) * half).map(move |x| (y * side + x) as usize * 3))
            .filter(|&i| (pixels[i], pixels[i + 1], pixels[i + 2]) == rgb)
            .count()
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
            ..RenderConfig::default()
        };
        let (pixels, side) =
            render_registration_rgb(&ref_points, &src_points, &ref_from_src, None, &config)
                .unwrap();
        assert_eq!(side, 128);
        let before_ref = count(&pixels, side, 0, 0, REF_RGB);
        let before_src = count(&pixels, side, 0, 0, SRC_RGB);
        assert!(
            before_ref > 50 && before_src > 50,
            "{before_ref} {before_src}"
        );
        assert_eq!(count(&pixels, side, 1, 0, REF_RGB), 0);
        assert!(count(&pixels, side, 1, 0, SRC_RGB) > 50);
        // A wrong estimate leaves ref visible after.
        let wrong = Isometry3::translation(-1.0, 0.0, 0.0);
        let (pixels, _) =
            render_registration_rgb(&ref_points, &src_points, &wrong, None, &config).unwrap();
        assert!(count(&pixels, side, 1, 0, REF_RGB) > 50);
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
        render_registration(
            &ref_points,
            &src_points,
            &shift,
            Some(&matches),
            &config,
            &path,
        )
        .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // The IHDR chunk holds width and height (big-endian) at bytes 16..24.
        assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 128);
        assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), 128);
        let empty = render_registration(&[], &src_points, &shift, None, &config, &path);
        assert!(matches!(
            empty,
            Err(RenderError::EmptyCloud { what: "ref" })
        ));
        let tiny = RenderConfig {
            panel_px: 0,
            ..config
        };
        assert!(matches!(
            render_registration(&ref_points, &src_points, &shift, None, &tiny, &path),
            Err(RenderError::InvalidConfig(_))
        ));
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
