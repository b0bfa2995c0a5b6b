//! One module per subcommand, each with its clap `Args` and a `run`.

pub mod adapt;
pub mod convert;
pub mod downsample;
pub mod equivariance;
pub mod eval;
pub mod eval_table;
pub mod info;
pub mod map;
pub mod models;
pub mod refine;
pub mod register;
pub mod report;
pub mod synth;
pub mod train;
pub mod trial;
