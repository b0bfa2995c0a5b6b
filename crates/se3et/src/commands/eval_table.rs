//! The tables of `se3et eval`: Markdown per pose estimator (per benchmark, scene, half and
//! protocol), and the per-trial CSV.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use se3et::data::threedmatch::{ADAPT_SCENES, EVAL_SCENES};
use se3et::registration::metrics::{ThreeDMatchPairEvaluation, summarize_3dmatch};

use super::trial::TrialRecord;

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

fn fmt(value: f64, digits: usize) -> String {
    if value.is_nan() {
        "–".into()
    } else {
        format!("{value:.digits$}")
    }
}

/// One table row over `records` (already one benchmark, one or all scenes).
fn table_row(label: &str, records: &[&TrialRecord], scene_averaged: bool) -> String {
    let by_scene: BTreeMap<&str, Vec<&TrialRecord>> =
        records.iter().fold(BTreeMap::new(), |mut m, r| {
            m.entry(r.scene.as_str()).or_insert_with(Vec::new).push(*r);
            m
        });
    let successes = records.iter().filter(|r| r.success).count();
    // Success rate, RRE and RTE of successes: per scene, then over scenes (the reference's rule).
    let per_scene = |f: &dyn Fn(&[&TrialRecord]) -> f64| -> f64 {
        if scene_averaged {
            mean(by_scene.values().map(|v| f(v)).filter(|v| !v.is_nan()))
        } else {
            f(records)
        }
    };
    let success_rate = per_scene(&|v| mean(v.iter().map(|r| f64::from(u8::from(r.success)))));
    let rre = per_scene(&|v| mean(v.iter().filter(|r| r.success).map(|r| r.rre_deg)));
    let rte = per_scene(&|v| mean(v.iter().filter(|r| r.success).map(|r| r.rte_m)));
    let time = mean(records.iter().map(|r| r.time_ms).filter(|t| !t.is_nan()));
    // IR, FMR and the gt.info RR through the reference aggregation (scene-averaged).
    let evaluations: Vec<ThreeDMatchPairEvaluation> = records
        .iter()
        .map(|r| ThreeDMatchPairEvaluation {
            scene: r.scene.clone(),
            ref_id: r.ref_id,
            src_id: r.src_id,
            inlier_ratio: r.inlier_ratio,
            covariance_error: r.covariance_error.unwrap_or(f64::NAN),
            rre_deg: r.rre_deg,
            rte_m: r.rte_m,
        })
        .collect();
    let summary = summarize_3dmatch(&evaluations);
    let rr_cov =
        if records.iter().all(|r| r.covariance_error.is_some()) && summary.num_recall_pairs > 0 {
            fmt(100.0 * summary.registration_recall, 1)
        } else {
            "–".into()
        };
    let failures = records.iter().filter(|r| r.error.is_some()).count();
    format!(
        "| {label} | {} | {successes}/{} | {} | {rr_cov} | {} | {} | {} | {} | {} | {failures} |\n",
        by_scene.len(),
        records.len(),
        fmt(100.0 * success_rate, 1),
        fmt(rre, 2),
        fmt(rte, 3),
        fmt(100.0 * summary.inlier_ratio, 1),
        fmt(100.0 * summary.feature_matching_recall, 1),
        fmt(time, 0),
    )
}

/// The results table under its `header` line: per pose estimator (or `auto` component), per
/// benchmark, one row per scene and scene-averaged rows (all scenes, each half of the 3DMatch
/// test split present), the original and rotated trials apart when `protocols`.
pub fn markdown_table(records: &[TrialRecord], header: &str, protocols: bool) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{header}\n");
    // One block per pose estimator, in the order of --poses.
    let mut poses: Vec<(Option<&str>, Vec<&TrialRecord>)> = Vec::new();
    for r in records {
        let pose = r.pose.as_deref();
        match poses.iter_mut().find(|(p, _)| *p == pose) {
            Some((_, recs)) => recs.push(r),
            None => poses.push((pose, vec![r])),
        }
    }
    for (pose, recs) in &poses {
        if let Some(pose) = pose {
            let _ = writeln!(s, "### `{pose}`\n");
        }
        pose_block(&mut s, recs, protocols);
    }
    hypotheses_block(&mut s, records);
    s.push_str(
        "\nRRE/RTE are over successful trials; RR (gt.info) uses the 3DMatch covariance criterion on non-consecutive pairs \
         (with rotations the gt.info covariance stays in the unrotated frame, as in the reference); IR at 0.1 m, FMR at IR ≥ 5 %.\n",
    );
    s
}

/// For `auto` trials: per benchmark, which source the answer came from, how often it was right,
/// and in how many trials some hypothesis was right (what a perfect choice would get).
fn hypotheses_block(s: &mut String, records: &[TrialRecord]) {
    let auto: Vec<&TrialRecord> = records
        .iter()
        .filter(|r| !r.hypotheses.is_empty())
        .collect();
    if auto.is_empty() {
        return;
    }
    let right = |h: &super::trial::HypothesisTrial| h.rre_deg < 15.0 && h.rte_m < 0.3;
    s.push_str("\n### `auto`: where the answers came from\n\n");
    s.push_str("| benchmark | source | chosen | right when chosen |\n| --- | --- | --- | --- |\n");
    let mut benchmarks: BTreeMap<&str, Vec<&TrialRecord>> = BTreeMap::new();
    for r in &auto {
        benchmarks.entry(r.benchmark.as_str()).or_default().push(r);
    }
    for (benchmark, recs) in &benchmarks {
        let mut sources: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
        for r in recs {
            for h in r.hypotheses.iter().filter(|h| h.chosen) {
                let entry = sources.entry(h.source.as_str()).or_default();
                entry.0 += 1;
                entry.1 += usize::from(right(h));
            }
        }
        for (source, (chosen, ok)) in &sources {
            let _ = writeln!(s, "| {benchmark} | {source} | {chosen} | {ok} |");
        }
        let any = recs
            .iter()
            .filter(|r| r.hypotheses.iter().any(right))
            .count();
        let _ = writeln!(
            s,
            "| {benchmark} | **some hypothesis right** | {any} of {} trials | |",
            recs.len()
        );
    }
}

/// The table of one pose estimator's `records`: per benchmark, one row per scene and a
/// scene-averaged row, with `protocols` the original (trial 0) and rotated (trials 1..) rows
/// apart; then how well its `reliable` flag sorts correct from wrong results.
fn pose_block(s: &mut String, records: &[&TrialRecord], protocols: bool) {
    s.push_str(
        "| benchmark / scene | scenes | successes | success % (RRE<15°, RTE<0.3 m) | RR % (gt.info) | RRE ° | RTE m | IR % | FMR % | time ms | errors |\n",
    );
    s.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    let mut benchmarks: BTreeMap<&str, Vec<&TrialRecord>> = BTreeMap::new();
    for r in records {
        benchmarks.entry(r.benchmark.as_str()).or_default().push(r);
    }
    for (benchmark, recs) in &benchmarks {
        let mut scenes: BTreeMap<&str, Vec<&TrialRecord>> = BTreeMap::new();
        for r in recs {
            scenes.entry(r.scene.as_str()).or_default().push(r);
        }
        for (scene, srecs) in &scenes {
            s.push_str(&table_row(&format!("{benchmark} / {scene}"), srecs, false));
        }
        s.push_str(&table_row(
            &format!("**{benchmark}** (scene mean)"),
            recs,
            true,
        ));
        for (half, scenes) in [("ADAPT", &ADAPT_SCENES), ("EVAL", &EVAL_SCENES)] {
            let in_half: Vec<&TrialRecord> = recs
                .iter()
                .filter(|r| scenes.contains(&r.scene.as_str()))
                .copied()
                .collect();
            if !in_half.is_empty() && in_half.len() < recs.len() {
                s.push_str(&table_row(
                    &format!("{benchmark}, {half} half (scene mean)"),
                    &in_half,
                    true,
                ));
            }
        }
        if protocols {
            let (original, rotated): (Vec<&TrialRecord>, Vec<&TrialRecord>) =
                recs.iter().partition(|r| r.trial == 0);
            s.push_str(&table_row(
                &format!("{benchmark}, original (trial 0)"),
                &original,
                true,
            ));
            s.push_str(&table_row(
                &format!("{benchmark}, rotated (trials 1..)"),
                &rotated,
                true,
            ));
        }
    }
    if benchmarks.len() > 1 {
        s.push_str(&table_row("**all** (scene mean)", records, true));
    }
    let flagged = records.iter().filter(|r| r.reliable).count();
    let correct = records.iter().filter(|r| r.success).count();
    let both = records.iter().filter(|r| r.reliable && r.success).count();
    let share = |k: usize, n: usize| fmt(100.0 * k as f64 / n as f64, 1);
    let _ = writeln!(
        s,
        "\nReliable flag: {flagged} trials flagged reliable, {both} of them correct (precision {} %); \
         {correct} correct, {both} of them flagged reliable ({} %).\n",
        share(both, flagged),
        share(both, correct)
    );
}

/// pairs.csv: one row per trial and pose estimator.
pub fn csv_text(records: &[TrialRecord]) -> String {
    let mut s = String::from(
        "benchmark,scene,ref_id,src_id,trial,pose,seed,success,rre_deg,rte_m,inlier_ratio,covariance_error,reliable,num_correspondences,time_ms,error",
    );
    for i in 0..3 {
        for j in 0..3 {
            let _ = write!(s, ",src_rot{i}{j}");
        }
    }
    for i in 0..3 {
        for j in 0..3 {
            let _ = write!(s, ",ref_rot{i}{j}");
        }
    }
    for i in 0..4 {
        for j in 0..4 {
            let _ = write!(s, ",est{i}{j}");
        }
    }
    s.push('\n');
    for r in records {
        let _ = write!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.benchmark,
            r.scene,
            r.ref_id,
            r.src_id,
            r.trial,
            r.pose.as_deref().unwrap_or(""),
            r.seed,
            r.success,
            r.rre_deg,
            r.rte_m,
            r.inlier_ratio,
            r.covariance_error.map_or(String::new(), |c| c.to_string()),
            r.reliable,
            r.num_correspondences,
            r.time_ms,
            r.error.as_deref().unwrap_or("").replace([',', '\n'], ";"),
        );
        for row in &r.src_rotation {
            for v in row {
                let _ = write!(s, ",{v}");
            }
        }
        for row in &r.ref_rotation {
            for v in row {
                let _ = write!(s, ",{v}");
            }
        }
        for row in &r.est_ref_from_src {
            for v in row {
                let _ = write!(s, ",{v}");
            }
        }
        s.push('\n');
    }
    s
}
