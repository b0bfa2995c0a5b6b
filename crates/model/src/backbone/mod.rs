//! The E2PN backbone (reference §3).
