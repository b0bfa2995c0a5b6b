//! Model configuration (TOML, official key names).
