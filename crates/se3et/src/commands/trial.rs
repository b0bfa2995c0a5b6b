//! The record of one `se3et eval` trial: a row of pairs.csv, an entry of pairs.json and a line
//! of the journal an interrupted run resumes from. The tables and the report read it.

use serde::{Deserialize, Serialize};

use se3et::registration::plausibility::Plausibility;

/// One hypothesis of an `auto` trial, against the ground truth.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HypothesisTrial {
    /// Where it comes from (`fpfh`, `se3et/ransac-1000`, `joint`, ...).
    pub source: String,
    /// Its verification score.
    pub score: f64,
    /// Its overlap shares at 1, 2, 3 point spacings.
    pub overlap: [f64; 3],
    /// Its normal agreement.
    pub normal_fit: f64,
    /// Its plausibility coverage.
    pub coverage: f64,
    /// Whether it passed the plausibility checks.
    pub plausible: bool,
    /// Whether auto returned it.
    pub chosen: bool,
    /// RRE against the ground truth, degrees.
    pub rre_deg: f64,
    /// RTE against the ground truth, metres.
    pub rte_m: f64,
    /// The pose (row-major 4x4).
    pub ref_from_src: [[f64; 4]; 4],
}

/// One evaluated trial (a row of pairs.csv / an entry of pairs.json and the journal).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrialRecord {
    /// Benchmark label.
    pub benchmark: String,
    /// Scene name.
    pub scene: String,
    /// Reference fragment id.
    pub ref_id: usize,
    /// Source fragment id.
    pub src_id: usize,
    /// Trial number (0 = as given or `--rotated`; 1.. = extra src rotations).
    pub trial: usize,
    /// The learned method's pose estimator (`lgr`, `ransac-N`) with `--poses`, else null.
    pub pose: Option<String>,
    /// Seed of the trial's rotations and of the method.
    pub seed: u64,
    /// Rotation applied to the ref cloud (row-major).
    pub ref_rotation: [[f64; 3]; 3],
    /// Rotation applied to the src cloud (row-major).
    pub src_rotation: [[f64; 3]; 3],
    /// Ground truth of the (rotated) pair.
    pub gt_ref_from_src: [[f64; 4]; 4],
    /// The estimate (identity when the method failed; see `error`).
    pub est_ref_from_src: [[f64; 4]; 4],
    /// Relative rotation error, degrees (null when the method failed).
    #[serde(with = "nan_as_null")]
    pub rre_deg: f64,
    /// Relative translation error, metres.
    #[serde(with = "nan_as_null")]
    pub rte_m: f64,
    /// Share of the method's correspondences within 0.1 m under the ground truth.
    pub inlier_ratio: f64,
    /// gt.info covariance error (null without gt.info).
    pub covariance_error: Option<f64>,
    /// The pair's gt.info information matrix (null without gt.info), for peers scoring their own
    /// estimates of the same trial (in the unrotated frame, as `covariance_error` uses it).
    pub information: Option<[[f64; 6]; 6]>,
    /// RRE < 15 deg and RTE < 0.3 m.
    pub success: bool,
    /// The method's reliability flag.
    pub reliable: bool,
    /// Number of putative correspondences.
    pub num_correspondences: usize,
    /// Wall-clock time of the method, ms.
    #[serde(with = "nan_as_null")]
    pub time_ms: f64,
    /// The method's error, when it failed.
    pub error: Option<String>,
    /// The voxel size the method worked at, metres (null when it failed).
    pub voxel_size_m: Option<f64>,
    /// The method's warnings (why a result is unreliable).
    pub warnings: Vec<String>,
    /// The plausibility checks behind `reliable` (FPFH).
    pub plausibility: Option<Plausibility>,
    /// (`auto`) every hypothesis with its score and its errors against the ground truth.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hypotheses: Vec<HypothesisTrial>,
    /// The pair's overlap ratio, where its list gives one.
    #[serde(default)]
    pub overlap: Option<f64>,
}

impl TrialRecord {
    /// The trial's identity in the journal: the pair, the trial and the pose label.
    pub fn key(&self) -> (String, String, usize, usize, usize, Option<String>) {
        (
            self.benchmark.clone(),
            self.scene.clone(),
            self.ref_id,
            self.src_id,
            self.trial,
            self.pose.clone(),
        )
    }
}

/// JSON has no NaN: a NaN is written as `null` and read back as NaN.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_nan() {
            s.serialize_none()
        } else {
            s.serialize_f64(*v)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}
