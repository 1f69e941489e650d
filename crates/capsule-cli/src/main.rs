//! `capsule`: the command-line entry point of the capsule localization cluster.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod traj;

/// Capsule endoscope localization: tools for trajectories, sessions and the service cluster.
#[derive(Debug, Parser)]
#[command(name = "capsule", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Trajectory metrics on TUM files (absolute and relative pose error, as evo computes them).
    #[command(subcommand)]
    Traj(traj::TrajCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Traj(cmd) => traj::run(cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line, for people and for scripts that grep stderr.
            eprintln!("capsule: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
