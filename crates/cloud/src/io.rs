//! Point cloud file formats.
