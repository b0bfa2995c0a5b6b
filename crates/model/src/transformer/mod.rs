//! The equivariant transformer (reference §4).
