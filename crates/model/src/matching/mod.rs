//! Matching and pose (reference §5): superpoint matching with dual normalisation, the
//! point-to-node partition into patches, learnable log-domain optimal transport, fine matching
//! (mutual top-k) and local-to-global registration (LGR), plus the RANSAC alternative.

pub mod lgr;
pub mod optimal_transport;
pub mod patches;
pub mod procrustes;
pub mod ransac;
pub mod superpoint;

pub use lgr::{FineMatches, FineMatchingConfig, PatchPairs, fine_matching_and_lgr};
pub use optimal_transport::{LearnableLogOptimalTransport, OptimalTransportConfig};
pub use patches::{NodePartition, point_to_node_partition};
pub use superpoint::{CoarseMatches, CoarseMatchingConfig, superpoint_matching};
