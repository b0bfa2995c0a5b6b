//! Matching and pose: superpoint matching, patches, optimal transport, fine matching, LGR (reference §5).
