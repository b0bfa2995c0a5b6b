//! FPFH features (Rusu et al. 2009) as Open3D defines them.
