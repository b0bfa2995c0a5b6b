//! The stack-mode multi-stage neighbour pyramid (reference §2.1).
