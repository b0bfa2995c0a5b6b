//! The HTML page `se3et eval` writes beside its tables: the results table, success against
//! overlap (inline SVG), and one picture per pair (its first trial) in `images/`, referenced by
//! relative paths, so the page opens offline.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, UnitQuaternion};
use se3et::PointCloud;
use se3et::registration::benchmark::GroundTruthPair;
use se3et::render::{RenderConfig, render_registration, success_overlap_svg};

use super::eval::TrialRecord;
use super::register::transform_cloud;

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn same_pair(pair: &GroundTruthPair, record: &TrialRecord) -> bool {
    pair.scene == record.scene && pair.ref_id == record.ref_id && pair.src_id == record.src_id
}

fn rotation(rows: &[[f64; 3]; 3]) -> Isometry3<f64> {
    let m = Matrix3::from_fn(|i, j| rows[i][j]);
    Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m)),
    )
}

/// Writes `report.html` and `images/*.png` into `dir` for `records` over the `pairs` (with their
/// clouds); `table` is the Markdown results table.
///
/// # Errors
/// When an image or the page cannot be written.
pub fn write(
    dir: &Path,
    records: &[TrialRecord],
    pairs: &[(&GroundTruthPair, PointCloud, PointCloud)],
    table: &str,
) -> anyhow::Result<()> {
    let images = dir.join("images");
    std::fs::create_dir_all(&images)
        .with_context(|| format!("cannot create {}", images.display()))?;
    let config = RenderConfig {
        panel_px: 240,
        ..RenderConfig::default()
    };
    let overlap_of = |r: &TrialRecord| {
        pairs
            .iter()
            .find(|(p, _, _)| same_pair(p, r))
            .and_then(|(p, _, _)| p.overlap)
    };
    let trials: Vec<(f64, bool)> = records
        .iter()
        .filter_map(|r| overlap_of(r).map(|o| (o, r.success)))
        .collect();

    let mut figures = String::new();
    for (pair, ref_cloud, src_cloud) in pairs {
        let Some(record) = records.iter().find(|r| r.trial == 0 && same_pair(pair, r)) else {
            continue;
        };
        let name = format!("{}_{}_{}.png", pair.scene, pair.ref_id, pair.src_id);
        let est = Matrix4::from_fn(|i, j| record.est_ref_from_src[i][j]);
        let est = se3et::geometry::se3::isometry_from_matrix(&est)
            .context("the estimate is not a rigid transform")?;
        let ref_moved = transform_cloud(ref_cloud, &rotation(&record.ref_rotation));
        let src_moved = transform_cloud(src_cloud, &rotation(&record.src_rotation));
        render_registration(
            &ref_moved.points,
            &src_moved.points,
            &est,
            None,
            &config,
            &images.join(&name),
        )?;
        let verdict = match (&record.error, record.success) {
            (Some(e), _) => format!("failed: {}", escape(e)),
            (None, true) => "success".into(),
            (None, false) => "failure".into(),
        };
        let _ = writeln!(
            figures,
            "<figure><img src=\"images/{name}\" alt=\"{scene} {r}-{s}\" width=\"480\" height=\"480\">\
             <figcaption>{scene} {r}–{s}: {verdict}, RRE {rre:.2}°, RTE {rte:.3} m, overlap {overlap}</figcaption></figure>",
            scene = escape(&pair.scene),
            r = pair.ref_id,
            s = pair.src_id,
            rre = record.rre_deg,
            rte = record.rte_m,
            overlap = pair.overlap.map_or("unknown".into(), |o| format!("{o:.2}")),
        );
    }
    let plot = if trials.is_empty() {
        "<p>No pair has an overlap ratio in its pair list, so there is no plot.</p>".to_string()
    } else {
        success_overlap_svg(&trials)?
    };
    let page = format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>se3et eval</title>\n\
         <style>body{{font-family:sans-serif;margin:2em}}figure{{display:inline-block;margin:0.5em}}\
         figcaption{{max-width:480px;font-size:0.9em}}pre{{background:#f6f6f6;padding:1em;overflow-x:auto}}</style>\
         </head><body>\n<h1>se3et eval</h1>\n<pre>{table}</pre>\n<h2>Success against overlap</h2>\n{plot}\n\
         <p>Dots: trials (green success at 1, red failure at 0); blue: success rate per 0.1 overlap bin.</p>\n\
         <h2>Pairs (first trial)</h2>\n<p>Each picture: top row before alignment, bottom row after (src moved by the \
         estimate); left column seen along +z (the fragment camera's axis), right column from above (turned 90° about \
         x). Orange: ref, blue: src, darker with depth.</p>\n{figures}</body></html>\n",
        table = escape(table),
    );
    let path = dir.join("report.html");
    std::fs::write(&path, page).with_context(|| format!("cannot write {}", path.display()))
}
