//! The in-process simulator: scenarios, the target and its detector, the multirotor, the
//! closed loop, metrics and plots.
//!
//! Owns: everything `boxtrack sim` (and `fake-detector`) needs to make up a world — the
//! ground truth, the detections a camera would give, the vehicle's response to setpoints —
//! and the measurement of how well the estimator and controller do in it. Must never: reach
//! into the estimator's or controller's internals (it drives them through their public
//! interfaces, exactly as `run` does), do network I/O, or draw a random number from anywhere
//! but its own seeded generator (`rng`).
//!
//! Layout: `rng` (deterministic PRNG), `trajectory` (target motion), `world` (target box,
//! projection, detector model), `vehicle` (multirotor), `scenario` (TOML files, built-ins),
//! `metrics` (the per-tick record and every reported figure), `plot` (SVG charts), `record` (CSV and figures),
//! `closed_loop` (one run of the whole loop), `envelope` (the grid of conditions `boxtrack
//! envelope` runs, its figures and heat map).

pub mod closed_loop;
pub mod envelope;
pub mod metrics;
/// The SVG charts, shared with `boxtrack report` (`crate::plot`).
pub use crate::plot;
pub mod record;
pub mod rng;
pub mod scenario;
pub mod trajectory;
pub mod vehicle;
pub mod world;
