//! The SE3ET pipeline, step by step as in the paper.
