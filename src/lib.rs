//! boxtrack: find, estimate and follow a moving target from camera bounding boxes, over
//! MAVLink, on PX4 and ArduPilot.
//!
//! The estimator (`estimator`) and controller (`controller`) are pure maths: no I/O, no
//! clock. `sim`, `runtime` (the live `run`) and replay are thin drivers over the same core,
//! so what is tested in simulation is what flies (DESIGN.md, "A layout that shows the
//! architecture").
//!
//! Naming: frames are suffixes (`v_ned_mps`, `r_c_ned_m`, `w_e_radps`); rotations are
//! `R_ab` (b → a); units are in names (`_m`, `_mps`, `_rad`, `_radps`, `_px`, `_s`).
#![allow(non_snake_case)]

pub mod camera;
pub mod clock;
pub mod commands;
pub mod config;
pub mod controller;
pub mod detection;
pub mod doctor;
pub mod estimator;
pub mod fake_detector;
pub mod flight;
pub mod fuzz;
pub mod geometry;
pub mod link;
pub mod out_dir;
pub mod plot;
pub mod replay;
pub mod report;
pub mod runtime;
pub mod sim;
pub mod small_list;
pub mod tlog;
pub mod tuning;
