//! The settings of the indoor generator ([`super::indoor`]), on their own so that the rooms
//! ([`super::room`]) and the scans of them ([`super::indoor`]) both import them from here.

use serde::{Deserialize, Serialize};

use super::not_positive;
use crate::error::{DataError, Result};

/// Settings of the indoor generator. Lengths in metres, angles in degrees where suffixed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IndoorConfig {
    /// Image width in pixels (Kinect: 640).
    pub image_width: usize,
    /// Image height in pixels (480).
    pub image_height: usize,
    /// Focal length in pixels (525).
    pub focal_px: f64,
    /// Cast one ray per `pixel_stride x pixel_stride` block, at a random offset per frame (16);
    /// fusing 50 jittered frames recovers the density a 2.5 cm voxel grid keeps.
    pub pixel_stride: usize,
    /// Nearest valid depth (0.5 m).
    pub min_depth_m: f64,
    /// Farthest valid depth (4.0 m).
    pub max_depth_m: f64,
    /// Depth noise `sigma = noise_base_m + noise_quadratic * (z - 0.4)^2` (0.0012, 0.0019).
    pub noise_base_m: f64,
    /// See `noise_base_m`.
    pub noise_quadratic: f64,
    /// Each scene's depth noise is the model above times a factor drawn log-uniformly from
    /// `[noise_scale_min, noise_scale_max]` (0.7, 2.5).
    pub noise_scale_min: f64,
    /// See `noise_scale_min`.
    pub noise_scale_max: f64,
    /// Share of pixels dropped at random, drawn per scene from `[dropout, dropout_max]`
    /// (0.02, 0.12).
    pub dropout: f64,
    /// See `dropout`.
    pub dropout_max: f64,
    /// Pixels whose view ray meets the surface at `|cos| <` a per-scene cut-off drawn from
    /// `[grazing_cos_min, grazing_cos_max]` are dropped (0.05, 0.25).
    pub grazing_cos_min: f64,
    /// See `grazing_cos_min`.
    pub grazing_cos_max: f64,
    /// Share of the depth noise variance that is spatially correlated (as the block matching
    /// of a structured-light sensor makes it), drawn per scene from
    /// `[0, correlated_noise_max]` (0.8); the rest is independent per pixel.
    pub correlated_noise_max: f64,
    /// Correlation length of that noise in pixels, drawn per scene from
    /// `[correlation_min_px, correlation_max_px]` (8, 40): a bilinear field over a grid of
    /// this cell size.
    pub correlation_min_px: f64,
    /// See `correlation_min_px`.
    pub correlation_max_px: f64,
    /// Static depth distortion of the sensor (as a Kinect's): depth times
    /// `1 + sum of 3 image-space cosines`, total amplitude drawn per scene from
    /// `[0, distortion_max]` (0.025, relative).
    pub distortion_max: f64,
    /// Share of scenes whose depth is quantised in disparity (0.5), with a step of
    /// `disparity_step_px` for a stereo baseline of `baseline_m` (Kinect: 1/8 px, 0.075 m).
    pub quantized_share: f64,
    /// See `quantized_share` (0.125 px).
    pub disparity_step_px: f64,
    /// See `quantized_share` (0.075 m).
    pub baseline_m: f64,
    /// Fusion misalignment: each frame's fusion pose drifts from the true one by a random walk
    /// whose per-frame rotation step (degrees, std per axis) is drawn per scene from
    /// `[0, drift_deg_max]` (0.1).
    pub drift_deg_max: f64,
    /// The translation step of the same walk, per axis, from `[0, drift_m_max]` (0.003 m).
    pub drift_m_max: f64,
    /// Fusion smoothing: after voxelisation each point moves this share of the way onto the
    /// plane of its neighbours within `smoothing_radius_m`; the share is drawn per scene from
    /// `[0, smoothing_max]` (0.9).
    pub smoothing_max: f64,
    /// See `smoothing_max` (0.05 m).
    pub smoothing_radius_m: f64,
    /// Depth frames fused per fragment (50).
    pub frames_per_fragment: usize,
    /// Fragments per scene (10).
    pub num_fragments: usize,
    /// Yaw swept by the camera within one fragment (25 deg).
    pub fragment_sweep_deg: f64,
    /// Yaw between the starts of consecutive fragments (32 deg).
    pub fragment_step_deg: f64,
    /// Voxel size of the fused fragments (0.025 m).
    pub voxel_size_m: f32,
    /// Smallest room side (3.5 m).
    pub room_min_m: f64,
    /// Largest room side (6.5 m).
    pub room_max_m: f64,
    /// Share of rooms with a plain rectangular footprint; the others are L-shaped, have a cut
    /// corner or an angled wall (0.3).
    pub rectangular_share: f64,
    /// Share of rooms with an alcove in one wall (0.3).
    pub alcove_share: f64,
    /// Scales the number of objects (clutter on surfaces, floor items, wall fittings) and, by
    /// its square root, of furniture pieces (1.5).
    pub clutter_density: f64,
    /// Free-standing furniture stops once a room has this many primitives (3000).
    pub max_primitives: usize,
}

impl Default for IndoorConfig {
    fn default() -> Self {
        Self {
            image_width: 640,
            image_height: 480,
            focal_px: 525.0,
            pixel_stride: 16,
            min_depth_m: 0.5,
            max_depth_m: 4.0,
            noise_base_m: 0.0012,
            noise_quadratic: 0.0019,
            noise_scale_min: 0.7,
            noise_scale_max: 2.5,
            dropout: 0.02,
            dropout_max: 0.12,
            grazing_cos_min: 0.05,
            grazing_cos_max: 0.25,
            correlated_noise_max: 0.8,
            correlation_min_px: 8.0,
            correlation_max_px: 40.0,
            distortion_max: 0.025,
            quantized_share: 0.5,
            disparity_step_px: 0.125,
            baseline_m: 0.075,
            drift_deg_max: 0.1,
            drift_m_max: 0.003,
            smoothing_max: 0.9,
            smoothing_radius_m: 0.05,
            frames_per_fragment: 50,
            num_fragments: 10,
            fragment_sweep_deg: 25.0,
            fragment_step_deg: 32.0,
            voxel_size_m: 0.025,
            room_min_m: 3.5,
            room_max_m: 6.5,
            rectangular_share: 0.3,
            alcove_share: 0.3,
            clutter_density: 2.2,
            max_primitives: 3000,
        }
    }
}

impl IndoorConfig {
    /// Checks the ranges.
    ///
    /// # Errors
    /// [`DataError::InvalidConfig`] naming the first bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, value: String, reason: &'static str| {
            Err(DataError::InvalidConfig {
                name,
                value,
                reason,
            })
        };
        if self.image_width == 0 || self.image_height == 0 || self.pixel_stride == 0 {
            return bad(
                "image_width/height/pixel_stride",
                format!(
                    "{}x{}/{}",
                    self.image_width, self.image_height, self.pixel_stride
                ),
                "must be positive",
            );
        }
        if not_positive(self.focal_px) {
            return bad("focal_px", self.focal_px.to_string(), "must be positive");
        }
        if !(self.min_depth_m > 0.0 && self.max_depth_m > self.min_depth_m) {
            return bad(
                "min_depth_m/max_depth_m",
                format!("{}/{}", self.min_depth_m, self.max_depth_m),
                "need 0 < min < max",
            );
        }
        if self.frames_per_fragment == 0 || self.num_fragments < 2 {
            return bad(
                "frames_per_fragment/num_fragments",
                format!("{}/{}", self.frames_per_fragment, self.num_fragments),
                "need >= 1 frame and >= 2 fragments",
            );
        }
        if not_positive(f64::from(self.voxel_size_m)) {
            return bad(
                "voxel_size_m",
                self.voxel_size_m.to_string(),
                "must be positive",
            );
        }
        if !(self.room_min_m >= 3.0 && self.room_max_m >= self.room_min_m) {
            return bad(
                "room_min_m/room_max_m",
                format!("{}/{}", self.room_min_m, self.room_max_m),
                "need 3 <= min <= max",
            );
        }
        let ranges = [
            (
                "noise_scale_min/max",
                self.noise_scale_min,
                self.noise_scale_max,
                f64::INFINITY,
            ),
            ("dropout/dropout_max", self.dropout, self.dropout_max, 0.999),
            (
                "grazing_cos_min/max",
                self.grazing_cos_min,
                self.grazing_cos_max,
                1.0,
            ),
        ];
        for (name, lo, hi, limit) in ranges {
            if !(lo >= 0.0 && lo <= hi && hi <= limit) {
                return bad(
                    name,
                    format!("{lo}/{hi}"),
                    "need 0 <= min <= max (and in range)",
                );
            }
        }
        if self.noise_scale_min <= 0.0 {
            return bad(
                "noise_scale_min",
                self.noise_scale_min.to_string(),
                "must be positive",
            );
        }
        for (name, value, limit) in [
            ("drift_deg_max", self.drift_deg_max, 10.0),
            ("drift_m_max", self.drift_m_max, 0.1),
            ("smoothing_max", self.smoothing_max, 1.0),
            ("distortion_max", self.distortion_max, 0.1),
            ("correlated_noise_max", self.correlated_noise_max, 1.0),
            ("quantized_share", self.quantized_share, 1.0),
            ("disparity_step_px", self.disparity_step_px, 10.0),
            ("baseline_m", self.baseline_m, 1.0),
            ("rectangular_share", self.rectangular_share, 1.0),
            ("alcove_share", self.alcove_share, 1.0),
            ("clutter_density", self.clutter_density, 10.0),
        ] {
            if !(0.0..=limit).contains(&value) {
                return bad(name, value.to_string(), "out of range");
            }
        }
        if !(self.correlation_min_px >= 1.0 && self.correlation_max_px >= self.correlation_min_px) {
            return bad(
                "correlation_min_px/correlation_max_px",
                format!("{}/{}", self.correlation_min_px, self.correlation_max_px),
                "need 1 <= min <= max",
            );
        }
        if not_positive(self.smoothing_radius_m) {
            return bad(
                "smoothing_radius_m",
                self.smoothing_radius_m.to_string(),
                "must be positive",
            );
        }
        Ok(())
    }
}
