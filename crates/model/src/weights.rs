//! Weights: safetensors with the official state-dict key names.
