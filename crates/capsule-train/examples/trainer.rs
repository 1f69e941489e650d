//! `capsule train` / `capsule eval` without the `capsule` binary (the same entry points):
//!
//! ```sh
//! cargo run --release -p capsule-train --example trainer -- train --data DIR --out models --variant fusion
//! cargo run --release -p capsule-train --example trainer -- eval models/fusion-... --data DIR --split test
//! ```

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "trainer", about = "Train and evaluate the fusion network (capsule-train)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train a network and publish its verified bundle.
    Train(capsule_train::cli::TrainArgs),
    /// Trajectory errors of bundles and of magnetic-only on a dataset split.
    Eval(capsule_train::cli::EvalArgs),
    /// Compute (or check) the feature cache of session files, timing each.
    Features(capsule_train::cli::FeaturesArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Train(a) => capsule_train::cli::run(&a),
        Command::Eval(a) => capsule_train::cli::run_eval(&a).map(|_| ()),
        Command::Features(a) => capsule_train::cli::run_features(&a),
    }
}
