//! The HTML page `se3et eval` writes beside its tables: the results as HTML tables, success
//! against overlap per method (inline SVG), and pictures of the first trials of pairs in
//! `images/`, failures first, referenced by relative paths, so the page opens offline.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, UnitQuaternion};
use se3et::PointCloud;
use se3et::render::{
    Drawing, RenderConfig, render_registration, shows_hypothesis, success_overlap_svg,
};

use super::register::transform_cloud;
use super::trial::TrialRecord;

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn rotation(rows: &[[f64; 3]; 3]) -> Isometry3<f64> {
    let m = Matrix3::from_fn(|i, j| rows[i][j]);
    Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m)),
    )
}

/// The Markdown of `se3et eval`'s tables as HTML: `| ... |` runs become tables (the row after
/// the header, `| --- |`, is dropped), `### x` headings, other lines paragraphs; `**x**` and
/// `` `x` `` become bold and code.
pub fn markdown_to_html(markdown: &str) -> String {
    let inline = |text: &str| {
        let mut out = String::new();
        let (mut bold, mut code) = (false, false);
        let mut rest = escape(text);
        while !rest.is_empty() {
            if let Some(tail) = rest.strip_prefix("**") {
                out += if bold { "</b>" } else { "<b>" };
                bold = !bold;
                rest = tail.to_string();
            } else if let Some(tail) = rest.strip_prefix('`') {
                out += if code { "</code>" } else { "<code>" };
                code = !code;
                rest = tail.to_string();
            } else {
                let c = rest.remove(0);
                out.push(c);
            }
        }
        out
    };
    let cells = |line: &str| -> Vec<String> {
        line.trim()
            .trim_matches('|')
            .split('|')
            .map(|c| c.trim().to_string())
            .collect()
    };
    let mut html = String::new();
    let mut in_table = false;
    for line in markdown.lines() {
        let is_row = line.trim_start().starts_with('|');
        if in_table && !is_row {
            html += "</tbody></table>\n";
            in_table = false;
        }
        if is_row {
            let row = cells(line);
            if row
                .iter()
                .all(|c| c.chars().all(|ch| ch == '-' || ch == ':'))
            {
                continue;
            }
            if !in_table {
                html += "<table><thead><tr>";
                for c in &row {
                    let _ = write!(html, "<th>{}</th>", inline(c));
                }
                html += "</tr></thead><tbody>\n";
                in_table = true;
                continue;
            }
            html += "<tr>";
            for c in &row {
                let _ = write!(html, "<td>{}</td>", inline(c));
            }
            html += "</tr>\n";
        } else if let Some(title) = line.strip_prefix("### ") {
            let _ = writeln!(html, "<h3>{}</h3>", inline(title));
        } else if !line.trim().is_empty() {
            let _ = writeln!(html, "<p>{}</p>", inline(line));
        }
    }
    if in_table {
        html += "</tbody></table>\n";
    }
    html
}

/// Reads a pair's two clouds: (scene, ref id, src id) -> (ref, src).
pub type LoadPair<'a> = dyn Fn(&str, usize, usize) -> anyhow::Result<(PointCloud, PointCloud)> + 'a;

/// `(overlap, success)` of a label's trials.
type OverlapTrials = Vec<(f64, bool)>;

/// Writes `report.html` and `images/*.png` into `dir` for `records`; `load` reads a pair's
/// clouds (scene, ref id, src id) for its picture; `table` is the Markdown results table. At
/// most `max_pictures` pictures, of the first label's trial-0 records: failures first, then
/// successes, each in list order.
///
/// # Errors
/// When a pair cannot be read, or an image or the page cannot be written.
pub fn write(
    dir: &Path,
    records: &[TrialRecord],
    load: &LoadPair<'_>,
    table: &str,
    max_pictures: usize,
) -> anyhow::Result<()> {
    let images = dir.join("images");
    std::fs::create_dir_all(&images)
        .with_context(|| format!("cannot create {}", images.display()))?;
    let config = RenderConfig {
        panel_px: 240,
        ..RenderConfig::default()
    };
    let first_label = records.first().and_then(|r| r.pose.clone());
    let mut by_label: Vec<(Option<String>, OverlapTrials)> = Vec::new();
    for r in records {
        let Some(overlap) = r.overlap else { continue };
        match by_label.iter_mut().find(|(l, _)| *l == r.pose) {
            Some((_, trials)) => trials.push((overlap, r.success)),
            None => by_label.push((r.pose.clone(), vec![(overlap, r.success)])),
        }
    }
    let mut plots = String::new();
    if by_label.is_empty() {
        plots += "<p>No pair has an overlap ratio in its pair list, so there is no plot.</p>\n";
    }
    for (label, trials) in &by_label {
        let name = label.as_deref().unwrap_or("the method");
        let _ = writeln!(
            plots,
            "<figure><figcaption><b>{}</b>: {} of {} trials</figcaption>{}</figure>",
            escape(name),
            trials.iter().filter(|t| t.1).count(),
            trials.len(),
            success_overlap_svg(trials)?
        );
    }

    let shown: Vec<&TrialRecord> = {
        let first: Vec<&TrialRecord> = records
            .iter()
            .filter(|r| r.trial == 0 && r.pose == first_label)
            .collect();
        let (failures, successes): (Vec<_>, Vec<_>) = first.into_iter().partition(|r| !r.success);
        failures
            .into_iter()
            .chain(successes)
            .take(max_pictures)
            .collect()
    };
    let mut figures = String::new();
    let mut by_pair: BTreeMap<(&str, usize, usize), Vec<&TrialRecord>> = BTreeMap::new();
    for r in records.iter().filter(|r| r.trial == 0) {
        by_pair
            .entry((r.scene.as_str(), r.ref_id, r.src_id))
            .or_default()
            .push(r);
    }
    for record in &shown {
        let (ref_cloud, src_cloud) = load(&record.scene, record.ref_id, record.src_id)?;
        let name = format!("{}_{}_{}.png", record.scene, record.ref_id, record.src_id);
        let est = Matrix4::from_fn(|i, j| record.est_ref_from_src[i][j]);
        let est = se3et::geometry::se3::isometry_from_matrix(&est)
            .context("the estimate is not a rigid transform")?;
        let ref_moved = transform_cloud(&ref_cloud, &rotation(&record.ref_rotation));
        let src_moved = transform_cloud(&src_cloud, &rotation(&record.src_rotation));
        // Plain text: the picture's caption strip takes it as is, the page escaped.
        let verdict = |r: &TrialRecord| match (&r.error, r.success) {
            (Some(e), _) => format!("failed: {e}"),
            (None, true) => format!("success, RRE {:.2}°, RTE {:.3} m", r.rre_deg, r.rte_m),
            (None, false) => format!("failure, RRE {:.2}°, RTE {:.3} m", r.rre_deg, r.rte_m),
        };
        let label = record.pose.as_deref().unwrap_or("");
        let overlap = record
            .overlap
            .map_or("unknown".into(), |o| format!("{o:.2}"));
        let shows = record
            .hypotheses
            .iter()
            .find(|h| h.chosen)
            .map(|w| shows_hypothesis(&w.source, w.score));
        let lines: Vec<String> = std::iter::once(format!(
            "{} {}–{}, overlap {overlap}: {label} {}",
            record.scene,
            record.ref_id,
            record.src_id,
            verdict(record)
        ))
        .chain(shows.clone())
        .collect();
        let drawing = Drawing {
            ref_points: &ref_moved.points,
            src_points: &src_moved.points,
            ref_from_src: &est,
            correspondences: None,
            caption: &lines,
        };
        render_registration(&drawing, &config, &images.join(&name))?;
        let mut caption = format!(
            "{scene} {r}–{s}, overlap {overlap}: <b>{label}</b> {verdict}",
            scene = escape(&record.scene),
            r = record.ref_id,
            s = record.src_id,
            label = escape(label),
            verdict = escape(&verdict(record)),
        );
        if let Some(shows) = shows {
            let _ = write!(caption, " ({})", escape(&shows));
        }
        for other in by_pair
            .get(&(record.scene.as_str(), record.ref_id, record.src_id))
            .into_iter()
            .flatten()
            .filter(|o| o.pose != record.pose)
        {
            let _ = write!(
                caption,
                "; {}: {}",
                escape(other.pose.as_deref().unwrap_or("")),
                escape(&verdict(other))
            );
        }
        let _ = writeln!(
            figures,
            "<figure><img src=\"images/{name}\" alt=\"{scene} {r}-{s}\" width=\"480\">\
             <figcaption>{caption}</figcaption></figure>",
            scene = escape(&record.scene),
            r = record.ref_id,
            s = record.src_id,
        );
    }
    let page = format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>se3et eval</title>\n\
         <style>body{{font-family:sans-serif;margin:2em}}figure{{display:inline-block;margin:0.5em;vertical-align:top}}\
         figcaption{{max-width:480px;font-size:0.9em}}table{{border-collapse:collapse;margin:0.5em 0 1.5em}}\
         th,td{{border:1px solid #ccc;padding:0.2em 0.5em;text-align:right}}th{{background:#f0f0f0}}\
         td:first-child{{text-align:left}}</style>\
         </head><body>\n<h1>se3et eval</h1>\n{tables}\n<h2>Success against overlap</h2>\n{plots}\n\
         <p>Dots: trials (green success at 1, red failure at 0); blue: success rate per 0.1 overlap bin.</p>\n\
         <h2>Pairs (first trial; failures first, at most {max_pictures})</h2>\n<p>Each picture: top row before \
         alignment, bottom row after (src moved by the estimate); left column seen along +z (the fragment camera's \
         axis), right column from above (turned 90° about x). Orange: ref, blue: src, darker with depth.</p>\n\
         {figures}</body></html>\n",
        tables = markdown_to_html(table),
    );
    let path = dir.join("report.html");
    std::fs::write(&path, page).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn markdown_tables_become_html_tables_with_their_cells_escaped() {
        let md = "method `auto`, seed 0\n\n### `fpfh`\n\n| a | b<c |\n| --- | --- |\n| **x** | 1 |\n\nafter\n";
        let html = markdown_to_html(md);
        assert_eq!(
            html,
            "<p>method <code>auto</code>, seed 0</p>\n<h3><code>fpfh</code></h3>\n\
             <table><thead><tr><th>a</th><th>b&lt;c</th></tr></thead><tbody>\n\
             <tr><td><b>x</b></td><td>1</td></tr>\n</tbody></table>\n<p>after</p>\n"
        );
    }
}
