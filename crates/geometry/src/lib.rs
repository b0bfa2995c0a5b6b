//! Geometry for se3et: rigid transforms and rotations on nalgebra (f64 for solving), finite rotation
//! groups (octahedral, icosahedral) with every index table the E2PN backbone needs, and weighted
//! Procrustes.
