//! Correspondences from features: mutual nearest neighbours in feature space.
