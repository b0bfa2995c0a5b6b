//! Deterministic voxel-grid subsampling.
