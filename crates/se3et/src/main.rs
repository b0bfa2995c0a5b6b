//! The `se3et` command-line tool.

use clap::{Parser, Subcommand};

mod commands;

/// jemalloc, configured in `.cargo/config.toml` to keep freed pages and use huge pages: the
/// network allocates and frees 10–500 MB tensors per op, and re-faulting them under the system
/// allocator doubled the forward time.
#[cfg(not(target_env = "msvc"))]
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// SE(3)-equivariant point cloud registration.
#[derive(Parser)]
#[command(name = "se3et", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a point cloud's format, point count, bounds and fields.
    Info(commands::info::Args),
    /// Convert a point cloud between formats (chosen by extension).
    Convert(commands::convert::Args),
    /// Voxel-grid subsample a point cloud.
    Downsample(commands::downsample::Args),
    /// Register two point clouds and print `ref_from_src`.
    Register(commands::register::Args),
    /// Refine a guess of `ref_from_src` by ICP alone (no global search).
    Refine(commands::refine::Args),
    /// Register a folder of scans into one map: poses of every scan and the merged cloud.
    Map(commands::map::Args),
    /// Evaluate registration over a benchmark's pairs.
    Eval(commands::eval::Args),
    /// Generate synthetic scan pairs with ground truth.
    Synth(commands::synth::Args),
    /// Measure the network's equivariance under the 24 octahedral rotations.
    Equivariance(commands::equivariance::Args),
    /// Train SE3ET from a training config, or resume a run.
    Train(commands::train::Args),
    /// Self-train the network on a folder of unlabeled scans, `auto` as the teacher, or resume.
    Adapt(commands::adapt::Args),
    /// List the shipped models, one line each (`--model NAME` picks one).
    Models(commands::models::Args),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // `adapt` and `map` register hundreds of pairs: their per-pair warnings would bury the
    // progress (the labels journal, edges.csv, say what each pair gave); SE3ET_LOG still overrides.
    let default_level = match cli.command {
        Command::Adapt(_) | Command::Map(_) => "error",
        _ => "warn",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("SE3ET_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level)),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let result = match cli.command {
        Command::Info(args) => commands::info::run(args),
        Command::Convert(args) => commands::convert::run(args),
        Command::Downsample(args) => commands::downsample::run(args),
        Command::Register(args) => commands::register::run(args),
        Command::Refine(args) => commands::refine::run(args),
        Command::Map(args) => commands::map::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Synth(args) => commands::synth::run(args),
        Command::Equivariance(args) => commands::equivariance::run(args),
        Command::Train(args) => commands::train::run(args),
        Command::Adapt(args) => commands::adapt::run(args),
        Command::Models(args) => commands::models::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
