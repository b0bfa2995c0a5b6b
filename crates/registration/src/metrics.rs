//! Registration metrics as the reference evaluates them (reference §7).
