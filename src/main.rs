//! The `boxtrack` command line: parses arguments and hands each subcommand to its module in
//! `boxtrack::commands`. Nothing else lives here.

use clap::{Parser, Subcommand};

use boxtrack::commands;

#[derive(Parser)]
#[command(name = "boxtrack", version, about = "Find, estimate and follow a moving target from camera bounding boxes, over MAVLink")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the closed loop in-process on a scenario (default: the paper's experiment).
    Sim(commands::sim::Args),
    /// Run the built-in grid of conditions over the built-in scenarios and report the
    /// operating envelope (table, --json, heat map).
    Envelope(commands::envelope::Args),
    /// Time the estimator step on a deterministic synthetic stream.
    Bench(commands::bench::Args),
    /// Fly: the live MAVLink runtime for PX4 offboard and ArduPilot GUIDED.
    Run(commands::run::Args),
    /// Validate a configuration file and print the effective configuration.
    CheckConfig(commands::check_config::Args),
    /// Read the vehicle's pose over MAVLink and send simulated detections of a scenario's target.
    FakeDetector(commands::fake_detector::Args),
    /// Re-run the estimator from a tlog and compare with the estimates it recorded.
    Replay(commands::replay::Args),
    /// Preflight check against the live autopilot: a checklist with the fix for each failure.
    Doctor(commands::doctor::Args),
    /// Write a flight's tlog as one self-contained HTML page: summary and plots.
    Report(commands::report::Args),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(a) => commands::sim::main(a),
        Command::Envelope(a) => commands::envelope::main(a),
        Command::Bench(a) => commands::bench::main(a),
        Command::Run(a) => commands::run::main(a),
        Command::CheckConfig(a) => match commands::check_config::main(a) {
            Ok(true) => Ok(()),
            Ok(false) => return std::process::ExitCode::from(2),
            Err(e) => Err(e),
        },
        Command::FakeDetector(a) => commands::fake_detector::main(a),
        Command::Replay(a) => commands::replay::main(a),
        Command::Report(a) => commands::report::main(a),
        Command::Doctor(a) => match commands::doctor::main(a) {
            Ok(true) => Ok(()),
            Ok(false) => return std::process::ExitCode::from(1),
            Err(e) => Err(e),
        },
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("boxtrack: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
