//! Correspondence RANSAC with Open3D semantics.
