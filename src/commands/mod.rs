//! One module per subcommand: its arguments (clap) and its entry point. These are the edges
//! of the program, so they use `anyhow`; everything they call returns typed errors.

pub mod bench;
pub mod check_config;
pub mod doctor;
pub mod envelope;
pub mod fake_detector;
pub mod replay;
pub mod report;
pub mod run;
pub mod sim;
