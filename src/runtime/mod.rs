//! The live runtime: `boxtrack run` on a companion computer next to the autopilot.
//!
//! Owns: the state machine (`supervisor`, sans-IO) and the tokio loop that moves data
//! between the link, the detection source, the estimator, the controller and the tlog
//! (`live`). Must never: contain estimation or control maths (those live in `estimator` and
//! `controller`), or command the vehicle outside the supervisor's rules.

pub mod config;
pub mod live;
pub mod realtime;
pub mod supervisor;

pub use config::RunConfig;
pub use live::{run, start, Latency, RunError, RunHandle, Summary};
