//! Normal estimation by PCA over k nearest neighbours.
