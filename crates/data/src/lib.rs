//! Datasets: 3DMatch/3DLoMatch and KITTI loaders for the official formats, synthetic indoor and
//! outdoor scene generators, and the streaming training-pair API.

pub mod error;
pub mod kitti;
pub mod pair_list;
pub mod pickle;
pub mod scan_files;
pub mod stream;
pub mod synth;
pub mod threedmatch;
pub mod torch;

pub use error::{DataError, Result};
