//! A run's outputs as text: the time-series CSV and the SVG figures (the paper's three:
//! trajectory in the plane, velocity in N and E, position error over time), and the figure of
//! `sim --compare`: every variant's errors over time overlaid.
//!
//! Owns: the CSV's columns and the figures' content. Must never: write files (the command
//! does), or compute a metric (that is `metrics`).

use std::fmt::Write;

use crate::sim::metrics::Sample;
use crate::sim::plot::{render, Legend, Panel, Series};

/// Columns of the CSV, in order.
pub const CSV_COLUMNS: &[&str] = &[
    "t_s",
    "frame",
    "outcome",
    "box_x0",
    "box_y0",
    "box_x1",
    "box_y1",
    "true_n_m",
    "true_e_m",
    "true_d_m",
    "true_vn_mps",
    "true_ve_mps",
    "est_n_m",
    "est_e_m",
    "est_d_m",
    "est_vn_mps",
    "est_ve_mps",
    "veh_n_m",
    "veh_e_m",
    "veh_d_m",
    "veh_roll_deg",
    "veh_pitch_deg",
    "veh_yaw_deg",
    "sp_vn_mps",
    "sp_ve_mps",
    "sp_vd_mps",
    "sp_yaw_rate_dps",
    "range_m",
    "pos_err_pct",
    "dist_err_m",
    "psi_deg",
    "nees",
    "nis",
    "q_vel",
    "edge_noise_px",
    "size_scale",
    "p_manoeuvre",
    "true_heading_deg",
    "est_heading_deg",
];

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x:.6}"))
}

/// The time series, one row per control tick.
pub fn csv(samples: &[Sample]) -> String {
    let mut s = CSV_COLUMNS.join(",");
    s.push('\n');
    for x in samples {
        let (roll, pitch, yaw) = x.vehicle.euler_rad();
        let b = x.bbox;
        let fields: Vec<String> = vec![
            format!("{:.4}", x.t_s),
            (x.is_frame as u8).to_string(),
            x.outcome.map_or("", |o| o.as_str()).to_owned(),
            opt(b.map(|b| b.x0)),
            opt(b.map(|b| b.y0)),
            opt(b.map(|b| b.x1)),
            opt(b.map(|b| b.y1)),
            format!("{:.6}", x.truth_centre_ned_m.x),
            format!("{:.6}", x.truth_centre_ned_m.y),
            format!("{:.6}", x.truth_centre_ned_m.z),
            format!("{:.6}", x.truth_v_ned_mps.x),
            format!("{:.6}", x.truth_v_ned_mps.y),
            opt(x.est_r_ned_m.map(|r| r.x)),
            opt(x.est_r_ned_m.map(|r| r.y)),
            opt(x.est_r_ned_m.map(|r| r.z)),
            opt(x.est_v_ned_mps.map(|v| v.x)),
            opt(x.est_v_ned_mps.map(|v| v.y)),
            format!("{:.6}", x.vehicle.r_ned_m.x),
            format!("{:.6}", x.vehicle.r_ned_m.y),
            format!("{:.6}", x.vehicle.r_ned_m.z),
            format!("{:.4}", roll.to_degrees()),
            format!("{:.4}", pitch.to_degrees()),
            format!("{:.4}", yaw.to_degrees()),
            format!("{:.6}", x.setpoint.v_ned_mps.x),
            format!("{:.6}", x.setpoint.v_ned_mps.y),
            format!("{:.6}", x.setpoint.v_ned_mps.z),
            format!("{:.4}", x.setpoint.yaw_rate_radps.to_degrees()),
            format!("{:.6}", (x.truth_centre_ned_m - x.r_c_ned_m).norm()),
            opt(x.pos_err_pct()),
            format!("{:.6}", x.true_distance_m() - x.d_des_m),
            opt(x.psi_rad.map(f64::to_degrees)),
            opt(x.nees),
            opt(x.nis.map(|n| n.0)),
            opt(x.q_vel),
            format!("{:.4}", x.edge_noise_px),
            format!("{:.5}", x.size_scale),
            opt(x.p_manoeuvre),
            format!("{:.6}", x.truth_heading_rad.to_degrees()),
            opt(x.est_heading_rad.map(f64::to_degrees)),
        ];
        let _ = writeln!(s, "{}", fields.join(","));
    }
    s
}

const TRUTH: &str = "#222222";
const ESTIMATE: &str = "#d62728";
const VEHICLE: &str = "#1f77b4";

fn series_of(samples: &[Sample], f: impl Fn(&Sample) -> Option<(f64, f64)>) -> Vec<(f64, f64)> {
    // Missing values break the line (NaN), so gaps show.
    samples.iter().filter(|s| s.is_frame).map(|s| f(s).unwrap_or((f64::NAN, f64::NAN))).collect()
}

/// The figures: `(file name, SVG text)`. `title` heads each figure (scenario and variant).
pub fn figures(samples: &[Sample], title: &str) -> Vec<(&'static str, String)> {
    let xy = Panel {
        title: format!("{title}: target trajectory in the plane (E vs N, m)"),
        x_label: "E (m)".into(),
        y_label: "N (m)".into(),
        equal_aspect: true,
        series: vec![
            Series::new("true target", TRUTH, false, series_of(samples, |s| Some((s.truth_centre_ned_m.y, s.truth_centre_ned_m.x)))),
            Series::new("estimated target", ESTIMATE, true, series_of(samples, |s| s.est_r_ned_m.map(|r| (r.y, r.x)))),
            Series::new("vehicle", VEHICLE, false, series_of(samples, |s| Some((s.vehicle.r_ned_m.y, s.vehicle.r_ned_m.x)))),
        ],
        ..Panel::default()
    };
    let vel = |axis: usize, name: &str| Panel {
        title: format!("{title}: target velocity, {name}"),
        x_label: "t (s)".into(),
        y_label: format!("v_{name} (m/s)"),
        equal_aspect: false,
        series: vec![
            Series::new("true", TRUTH, false, series_of(samples, |s| Some((s.t_s, s.truth_v_ned_mps[axis])))),
            Series::new("estimated", ESTIMATE, true, series_of(samples, |s| s.est_v_ned_mps.map(|v| (s.t_s, v[axis])))),
        ],
        ..Panel::default()
    };
    let err = Panel {
        title: format!("{title}: position error of the target centre"),
        x_label: "t (s)".into(),
        y_label: "error (% of range)".into(),
        equal_aspect: false,
        series: vec![Series::new("|r̂ − r| / range", ESTIMATE, false, series_of(samples, |s| s.pos_err_pct().map(|e| (s.t_s, e))))],
        ..Panel::default()
    };
    let dist = Panel {
        title: format!("{title}: distance to the target centre minus the desired"),
        x_label: "t (s)".into(),
        y_label: "distance error (m)".into(),
        equal_aspect: false,
        series: vec![Series::new("d − d_des", VEHICLE, false, series_of(samples, |s| Some((s.t_s, s.true_distance_m() - s.d_des_m))))],
        ..Panel::default()
    };
    vec![
        ("trajectory_xy.svg", render(&[xy])),
        ("velocity_xy.svg", render(&[vel(0, "N"), vel(1, "E")])),
        ("position_error.svg", render(&[err, dist])),
    ]
}

/// One line colour per variant of `sim --compare` (four variants; more cycle).
const VARIANT_COLOURS: &[&str] = &["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"];

/// The file `sim --compare` writes the comparison to, next to the variants' directories.
pub const COMPARISON_FIGURE: &str = "compare.svg";

/// The variants side by side: each one's position error (% of range) and horizontal velocity
/// error (m/s) over time, overlaid on the same axes, the legend under each plot (four lines
/// across the whole plot leave no corner free). `variants` are (label, samples of one run).
pub fn comparison_figure(variants: &[(&str, &[Sample])], title: &str) -> String {
    let panel = |what: &str, y_label: &str, value: fn(&Sample) -> Option<f64>| Panel {
        title: format!("{title}: {what}"),
        x_label: "t (s)".into(),
        y_label: y_label.into(),
        series: variants
            .iter()
            .enumerate()
            .map(|(i, (label, samples))| {
                let colour = VARIANT_COLOURS[i % VARIANT_COLOURS.len()];
                Series::new(label, colour, false, series_of(samples, |s| value(s).map(|v| (s.t_s, v))))
            })
            .collect(),
        legend: Legend::Below,
        ..Panel::default()
    };
    render(&[
        panel("position error of the target centre", "error (% of range)", Sample::pos_err_pct),
        panel("horizontal velocity error |v̂ − v| (N, E)", "velocity error (m/s)", horizontal_velocity_error_mps),
    ])
}

/// |v̂ − v| over N and E (m/s), when there is an estimate.
fn horizontal_velocity_error_mps(s: &Sample) -> Option<f64> {
    s.est_v_ned_mps.map(|v| (v - s.truth_v_ned_mps).xy().norm())
}
