//! Datasets: 3DMatch/3DLoMatch and KITTI loaders for the official formats, synthetic indoor and
//! outdoor scene generators, and the streaming training-pair API.
