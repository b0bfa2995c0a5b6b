//! se3et: SE(3)-equivariant registration of two partial point clouds (Lin, Zhu, Ghaffari, RA-L 2024).
//!
//! The facade over the workspace crates, re-exported here so that one dependency is enough.

pub use se3et_cloud as cloud;
pub use se3et_data as data;
pub use se3et_geometry as geometry;
#[cfg(feature = "network")]
pub use se3et_model as model;
pub use se3et_registration as registration;
