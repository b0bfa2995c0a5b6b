//! The SE3ET network on burn (paper §IV): the E2PN backbone over the octahedral group, the
//! equivariant transformer, superpoint and fine matching with optimal transport, and pose by LGR.
//!
//! Shape legend: `N` points, `A` anchors (6), `G` group elements (24), `C` channels,
//! `K` neighbours or patch points, `H` heads.

pub mod backbone;
pub mod config;
pub mod error;
pub mod matching;
pub mod se3et;
pub mod transformer;
pub mod weights;

pub use error::ModelError;
