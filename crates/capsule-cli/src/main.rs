//! `capsule`: the command-line entry point of the capsule localization cluster.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod certs;
mod demo;
mod locate;
mod plot;
mod serve;
mod sessions;
mod sim;
mod stream;
mod token;
mod traj;
mod vision;
mod vo;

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
    /// Simulate one capsule session (camera frames, Hall-array readings, exact ground truth)
    /// into an MCAP file that Foxglove and the MCAP CLI open.
    Simulate(sim::SimulateArgs),
    /// Simulate a paper-shaped data set (stomachs x cameras, trajectories of every level) with
    /// a manifest splitting train/validation/test by stomach and camera.
    Dataset(sim::DatasetArgs),
    /// Render one frame of every stomach x camera into a PNG, to see what the data looks like.
    ContactSheet(sim::ContactSheetArgs),
    /// Farneback dense optical flow between two images (OpenCV's parameters), written as a
    /// Middlebury .flo, and/or its end-point error against a ground truth.
    Flow(vision::FlowArgs),
    /// Multi-scale Frangi vesselness of an image, written as a float32 .npy, called like
    /// scikit-image's `filters.frangi`.
    Vessels(vision::VesselsArgs),
    /// Run the magnetic localizer over a recording (a session file or a magnetic-real CSV
    /// table): the magnet's trajectory as TUM and a CSV of fit diagnostics.
    Locate(locate::LocateArgs),
    /// The whole system in one command: simulates a held-out session, starts every service in
    /// this process, streams the session through Fusion as a remote client would, and prints
    /// the trajectory error of the fused, magnetic-only and DVO estimates and the latency.
    Demo(demo::DemoArgs),
    /// Run the cluster's services: all of them in this process (default), or one.
    Serve(Box<serve::ServeArgs>),
    /// Stream a session file to a running Fusion service and write the returned trajectory.
    Stream(stream::StreamArgs),
    /// The session store: list, show, export (TUM, CSV, FHIR R4, MCAP), watch a running
    /// session, delete, and the audit trail; from a fusion service or the database itself.
    Sessions(sessions::SessionsArgs),
    /// Bearer tokens for services started with `--auth-tokens`.
    #[command(subcommand)]
    Token(token::TokenCommand),
    /// A development PKI for TLS: a CA, a server certificate for the given hosts (also usable
    /// as the services' client certificate for mutual TLS) and a client certificate.
    Certs(certs::CertsArgs),
    /// Train the fusion network (or its DVO ablation) on a data set from `capsule dataset`, on
    /// CPU, and publish a verified model bundle (ONNX + manifest) into a registry directory.
    Train(capsule_train::cli::TrainArgs),
    /// Evaluate model bundles on a data set split: ATE per session and overall, against
    /// magnetic-only, and the error against path length.
    Eval(capsule_train::cli::EvalArgs),
    /// Classical visual odometry over a recording (corners, KLT, RANSAC essential matrix), its
    /// steps scaled by the magnetic filter, alone or fused with the magnetic fits (EKF), as TUM.
    Vo(vo::VoArgs),
    /// Fill the feature cache (preprocessing and magnetic fits) of session files, as training
    /// does first.
    Features(capsule_train::cli::FeaturesArgs),
}

/// The async runtime of the commands that talk gRPC (one worker per core).
fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Traj(cmd) => traj::run(cmd),
        Command::Simulate(args) => sim::simulate(args),
        Command::Dataset(args) => sim::dataset(args),
        Command::ContactSheet(args) => sim::contact_sheet(args),
        Command::Flow(args) => vision::flow(args),
        Command::Vessels(args) => vision::vessels(args),
        Command::Locate(args) => locate::run(args),
        Command::Demo(args) => runtime().and_then(|rt| demo::run(args, &rt)),
        Command::Serve(args) => runtime().and_then(|rt| serve::run(*args, &rt)),
        Command::Stream(args) => runtime().and_then(|rt| stream::run(args, &rt)),
        Command::Sessions(args) => runtime().and_then(|rt| sessions::run(args, &rt)),
        Command::Token(cmd) => token::run(cmd),
        Command::Certs(args) => certs::run(args),
        Command::Train(args) => capsule_train::cli::run(&args),
        Command::Eval(args) => capsule_train::cli::run_eval(&args).and_then(|report| match (&args.plot, report) {
            (Some(path), Some(report)) => plot::write_length_plot(path, &report),
            _ => Ok(()),
        }),
        Command::Vo(args) => vo::run(args),
        Command::Features(args) => capsule_train::cli::run_features(&args),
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
