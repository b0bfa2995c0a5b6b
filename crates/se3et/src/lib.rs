//! se3et: SE(3)-equivariant registration of two partial point clouds (Lin, Zhu, Ghaffari, RA-L 2024).
//!
//! The facade over the workspace crates, re-exported here so that one dependency is enough, and
//! [`register`], the one-call registration of two clouds.

pub use se3et_cloud as cloud;
pub use se3et_data as data;
pub use se3et_geometry as geometry;
#[cfg(feature = "network")]
pub use se3et_model as model;
#[cfg(feature = "network")]
pub mod adapt;
#[cfg(feature = "network")]
pub mod auto;
#[cfg(feature = "network")]
pub mod guess;
#[cfg(feature = "network")]
pub mod models;
#[cfg(feature = "network")]
pub mod network;
pub use se3et_registration as registration;
pub mod render;

pub use se3et_cloud::PointCloud;
pub use se3et_registration::pipeline::{FpfhPipelineConfig, RegistrationResult, VoxelSize};

use serde::{Deserialize, Serialize};

/// Registration methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The classical global pipeline: voxel, normals, FPFH, mutual matching, RANSAC, ICP.
    #[default]
    Fpfh,
    /// The SE3ET network (wired by the model crate).
    Se3et,
}

impl Method {
    /// The name used in results and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fpfh => "fpfh",
            Self::Se3et => "se3et",
        }
    }
}

/// How the input of the learned method is brought to the model's scale.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputScale {
    /// From the clouds' point spacing against the model's first voxel, rounded to a power of two
    /// (so that rescaling is exact in floating point).
    #[default]
    Auto,
    /// Multiply the input coordinates by this factor (`1`: no rescaling).
    Factor(f64),
}

impl std::str::FromStr for InputScale {
    type Err = String;

    /// `auto` or a positive factor.
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Ok(Self::Factor(f)),
            _ => Err(format!("expected `auto` or a positive factor, got `{s}`")),
        }
    }
}

/// An estimator of the final pose from the network's fine correspondences (reference §5
/// step 6) of the learned method. Written `lgr` or `ransac-N` (`N` ≥ 3, the official
/// `--method=ransac --num_corr=N`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum PoseChoice {
    /// Local-to-global registration (the official default).
    Lgr,
    /// Correspondence RANSAC on this many highest-scoring correspondences.
    Ransac(usize),
}

impl std::fmt::Display for PoseChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Lgr => write!(f, "lgr"),
            Self::Ransac(n) => write!(f, "ransac-{n}"),
        }
    }
}

impl From<PoseChoice> for String {
    fn from(choice: PoseChoice) -> Self {
        choice.to_string()
    }
}

impl TryFrom<String> for PoseChoice {
    type Error = String;

    fn try_from(text: String) -> Result<Self, Self::Error> {
        text.parse()
    }
}

impl std::str::FromStr for PoseChoice {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let bad = || format!("pose estimator `{text}`: expected `lgr` or `ransac-N` with N >= 3");
        if text == "lgr" {
            return Ok(Self::Lgr);
        }
        let n: usize = text
            .strip_prefix("ransac-")
            .ok_or_else(bad)?
            .parse()
            .map_err(|_| bad())?;
        if n < 3 {
            return Err(bad());
        }
        Ok(Self::Ransac(n))
    }
}

/// Options of [`register`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RegisterOptions {
    /// Which method registers the clouds (default: FPFH).
    pub method: Method,
    /// Settings of the FPFH pipeline (used by [`Method::Fpfh`]); the voxel size defaults to
    /// `auto`, chosen from the clouds.
    pub fpfh: FpfhPipelineConfig,
}

/// Errors of the facade.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The classical pipeline failed.
    #[error(transparent)]
    Registration(#[from] se3et_registration::RegistrationError),
    /// The method exists but is not available in this build or call.
    #[error("method `{method}` is not available: {reason}")]
    MethodUnavailable {
        /// The method asked for.
        method: &'static str,
        /// Why.
        reason: &'static str,
    },
}

/// Registers `src` onto `ref_`: the result's `ref_from_src` maps src points into the ref frame.
///
/// # Example
/// ```
/// use se3et::{register, RegisterOptions};
///
/// let ref_cloud = se3et::cloud::io::read("../../data/demo/ref.npy")?;
/// let src_cloud = se3et::cloud::io::read("../../data/demo/src.npy")?;
/// let result = register(&ref_cloud, &src_cloud, &RegisterOptions::default())?;
/// assert!(result.reliable && result.num_correspondences > 0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// # Errors
/// [`Error::Registration`] for bad clouds or a failing stage, [`Error::MethodUnavailable`] for
/// `Method::Se3et` until the network method is wired.
pub fn register(
    ref_: &PointCloud,
    src: &PointCloud,
    options: &RegisterOptions,
) -> Result<RegistrationResult, Error> {
    match options.method {
        Method::Fpfh => Ok(se3et_registration::pipeline::register_fpfh(
            ref_,
            src,
            &options.fpfh,
        )?),
        Method::Se3et => Err(Error::MethodUnavailable {
            method: "se3et",
            reason: "the se3et method needs the network feature and is wired by the model crate",
        }),
    }
}

/// The seed of one trial of a benchmark run: FNV-1a over the pair's identity and `role`
/// (`"method"`, `"ref"`, `"src"`), mixed with the base seed (splitmix64 finaliser). `se3et eval`
/// and the Python package's `evaluate` and Ray runner derive every per-pair seed this way, so
/// their results agree pair by pair.
pub fn trial_seed(
    base: u64,
    scene: &str,
    ref_id: usize,
    src_id: usize,
    trial: usize,
    role: &str,
) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in format!("{scene}/{ref_id}/{src_id}/{trial}/{role}").bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    let mut z = h ^ base.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The file of fragment `cloud_bin_<id>` of `scene`: `<root>/<scene>/cloud_bin_<id>.<ext>` for
/// the first extension present of npy, ply, pcd, pth; `None` when no file exists.
pub fn fragment_path(root: &std::path::Path, scene: &str, id: usize) -> Option<std::path::PathBuf> {
    let dir = root.join(scene);
    ["npy", "ply", "pcd", "pth"]
        .iter()
        .map(|ext| dir.join(format!("cloud_bin_{id}.{ext}")))
        .find(|path| path.is_file())
}

/// Loads fragment `cloud_bin_<id>` of `scene` ([`fragment_path`]; `.pth` is the official
/// distribution format, read by the data crate's safe pickle reader). `Ok(None)` when no file
/// exists.
///
/// # Errors
/// When the file exists but cannot be read.
pub fn load_fragment(
    root: &std::path::Path,
    scene: &str,
    id: usize,
) -> Result<Option<PointCloud>, se3et_data::DataError> {
    fragment_path(root, scene, id)
        .map(|path| read_cloud(&path))
        .transpose()
}

/// Reads a point cloud file in any format se3et knows: those of `se3et::cloud::io` by
/// extension, and the 3DMatch benchmark's `.pth` (a torch-saved array, read by the data crate's
/// safe pickle reader; points only).
///
/// # Errors
/// When the file is missing, malformed or empty, naming it.
pub fn read_cloud(path: &std::path::Path) -> Result<PointCloud, se3et_data::DataError> {
    if se3et_data::threedmatch::is_pth(path) {
        Ok(PointCloud::from_points(
            se3et_data::threedmatch::read_fragment(path)?,
        ))
    } else {
        Ok(se3et_cloud::io::read(path)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_choices_round_trip_through_their_names_and_malformed_names_are_refused() {
        for choice in [
            PoseChoice::Lgr,
            PoseChoice::Ransac(3),
            PoseChoice::Ransac(5000),
        ] {
            assert_eq!(choice.to_string().parse::<PoseChoice>(), Ok(choice));
        }
        assert_eq!("ransac-250".parse(), Ok(PoseChoice::Ransac(250)));
        for bad in [
            "",
            "LGR",
            "ransac",
            "ransac-",
            "ransac-2",
            "ransac-x",
            "ransac--5",
            "ransac-5 ",
        ] {
            let message = bad.parse::<PoseChoice>().unwrap_err();
            assert!(message.contains("ransac-N"), "{bad:?}: {message}");
        }
    }
}
