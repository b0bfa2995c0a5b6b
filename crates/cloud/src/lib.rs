//! Point clouds for se3et: the [`PointCloud`] type, file formats (PLY, PCD, NPY, XYZ, KITTI .bin),
//! deterministic voxel subsampling, KD-tree and grid neighbour search and the stack-mode neighbour pyramid
//! that the E2PN backbone consumes (reference §2.1).

pub mod error;
pub mod grid;
pub mod io;
pub mod neighbors;
pub mod point_cloud;
pub mod pyramid;
pub mod voxel;

pub use error::CloudError;
pub use point_cloud::PointCloud;
