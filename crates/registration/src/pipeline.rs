//! The global pipeline: voxel -> normals -> FPFH -> mutual matching -> RANSAC -> ICP.
