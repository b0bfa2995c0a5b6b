//! ICP, point-to-point and point-to-plane.
