//! Classical registration and evaluation: correspondence and feature RANSAC, ICP, normals and FPFH,
//! the global FPFH pipeline, ICP alone from a guess, the metrics of the SE3ET evaluation (RR, IR, FMR, RRE, RTE),
//! and the pose graph of many scans (`pose_graph`).

pub mod benchmark;
pub mod cycles;
pub mod error;
pub mod fpfh;
pub mod icp;
pub mod mapping;
pub mod matching;
pub mod metrics;
pub mod normals;
pub mod pipeline;
pub mod plausibility;
pub mod pose_graph;
pub mod pose_rows;
pub mod ransac;
pub mod refine;
pub mod scale;
pub mod verify;

pub use error::RegistrationError;
