//! The operating envelope: a built-in grid of conditions over the built-in scenarios, each
//! cell run over several seeds, and the few figures per cell that say whether the tracker
//! holds there.
//!
//! Owns: the grid (which conditions, applied how), the per-run envelope metrics, the worst
//! seed and mean per cell, the targets the summary judges, and the heat map. Must never:
//! change the estimator's or controller's configuration to suit a condition except where the
//! condition is something a user would tell them (a camera setup's `d_exp` and mount): the
//! detector's noise, the real target's size, dropouts, blackouts, the vehicle's response and
//! the latency are the world's, and the estimator is told nothing about them.
//!
//! # The grid
//! Each scenario in [`SCENARIOS`] is run as it is (`base`) and with one of its values changed
//! ([`conditions`]): detector edge noise 0.5, 1, 2, 3, 5, 8 px; random dropout 0, 20, 40 %;
//! random blackouts of exactly 1, 2, 4 s every 6–10 s from 8 s on (replacing the scenario's
//! own); 40 % dropout with 4-s blackouts; the real target ×0.7 and ×1.3 the size the
//! estimator is told; camera setups 1 m up level with d_exp 5.5 m, 6 m up 30° down with
//! d_exp 12 m, 20 m up 45° down with d_exp 25 m (d_exp is then the range along the tilted
//! axis, on which the controller holds the target: `x2* = 0` in the estimator frame, which
//! keeps the mount's tilt; the vehicle starts `height` up at range d_exp); vehicle velocity response τ 0.3 and 0.8 s;
//! detection latency 0 and 80 ms. A condition that leaves a scenario as it was (2 px on a
//! 2-px scenario, τ 0.3 on a τ-0.3 vehicle) is the `base` cell and is not run twice. Runs
//! are cut to `duration_cap_s` (the command's `--duration`).
//!
//! # Metrics (per run; a cell reports the worst seed and the mean)
//! - `in_view_pct`, `pos_mean_pct`, `pos_p95_pct`, `vel_rmse`, `anees`: as `sim::metrics`
//!   defines them (`in_fov_pct`, `pos_err_pct_mean`, `pos_err_pct_p95`, `vel_rmse`, `anees`).
//! - `resets_outside`: resets and reinitialisations of the filter (the ones
//!   `Metrics::estimator_resets` counts) at a time not inside a blackout or the
//!   [`BLACKOUT_GRACE_S`] after one.
//! - `reacquired_pct`: blackouts that ended and were followed by a detection before the next
//!   one, in % of the blackouts that ended (NaN, shown `–`, when there were none).
//! - `min_range`: the smallest distance from the camera to the target's centre over the whole
//!   run, divided by the controller's `d_exp` (a near pass is a crash).
//! - `max_tilt_deg`: the vehicle's largest tilt.
//!
//! # Targets (judged on the worst seed; a NaN fails)
//! in view ≥ 99 %, position error mean ≤ 2 % and p95 ≤ 5 % of range, velocity RMSE ≤ 0.30
//! m/s, min range ≥ 0.5 d_exp, ANEES ≤ 2 × 14.45 (twice the upper edge of the 95 % band of
//! χ²(6), the band of a one-run average), no resets outside blackouts. A cell's own
//! conditions change three of them ([`CellClass`], issue 9's table):
//! - blackouts of 2 s or more (the condition's or the scenario's own): the prediction through
//!   them is judged too, so mean ≤ 3 %, p95 ≤ 15 %, velocity RMSE ≤ 0.5 m/s;
//! - otherwise, a target without manoeuvres ([`MANOEUVRE_FREE`]) and detector noise ≤ 5 px:
//!   velocity RMSE ≤ 0.15 m/s (a constant-velocity filter matched to the motion);
//! - any blackouts: every one re-acquired (`reacquired_pct` = 100).
//!
//! The envelope reports them; it judges nothing that flies.
//!
//! Deterministic: every run is a function of its cell and seed, so the result does not depend
//! on the number of threads or the order they finish in.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use serde::Serialize;

use crate::sim::closed_loop::{run, RunError, RunOutput, Variant};
use crate::sim::metrics::{anees_band, chi2_band_95};
use crate::sim::scenario::Scenario;
use crate::sim::world::RandomOcclusions;

/// The scenarios of the grid (all built-ins).
pub const SCENARIOS: &[&str] = &["paper", "figure8", "stop-and-go", "occlusions", "sprint", "u-turn", "slalom", "brake", "head-on", "pedestrian"];

/// A reset this long after a blackout's end still counts as the blackout's.
pub const BLACKOUT_GRACE_S: f64 = 1.0;

/// The scenarios whose target holds a near-constant velocity (gentle turns, no stops): the
/// cells where a constant-velocity filter is the right model and the velocity target is
/// tighter ([`CellClass`]).
pub const MANOEUVRE_FREE: &[&str] = &["paper", "occlusions"];

/// Blackouts at least this long are judged on the looser targets ([`CellClass`]).
pub const LONG_BLACKOUT_S: f64 = 2.0;

/// Detector noise up to which a manoeuvre-free cell is held to the tighter velocity target.
pub const TIGHT_VELOCITY_MAX_NOISE_PX: f64 = 5.0;

/// What about a cell changes its targets (module doc, "Targets").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CellClass {
    /// The detector has blackouts (the condition's or the scenario's own).
    pub blackouts: bool,
    /// Some blackout lasts [`LONG_BLACKOUT_S`] or more.
    pub long_blackouts: bool,
    /// A [`MANOEUVRE_FREE`] scenario with noise ≤ [`TIGHT_VELOCITY_MAX_NOISE_PX`].
    pub steady_target: bool,
}

impl CellClass {
    pub fn of(scenario_name: &str, scenario: &Scenario) -> Self {
        let d = &scenario.detector;
        let longest_s = d
            .occlusions
            .iter()
            .map(|o| o[1])
            .chain(d.random_occlusions.iter().map(|r| r.duration_s[1]))
            .fold(0.0, f64::max);
        Self {
            blackouts: longest_s > 0.0,
            long_blackouts: longest_s >= LONG_BLACKOUT_S,
            steady_target: MANOEUVRE_FREE.contains(&scenario_name) && d.edge_noise_px <= TIGHT_VELOCITY_MAX_NOISE_PX,
        }
    }
}

/// One change to a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Condition {
    /// The scenario as it is.
    Base,
    /// Detector edge noise σ (px); the estimator is told nothing.
    EdgeNoise { px: f64 },
    /// Random dropout probability per frame.
    Dropout { fraction: f64 },
    /// Random blackouts of exactly `s` seconds, every 6–10 s from 8 s on.
    Blackouts { s: f64 },
    /// Both.
    DropoutBlackouts { fraction: f64, s: f64 },
    /// The real target's length, width and height × `k`; the estimator keeps its size.
    TargetScale { k: f64 },
    /// Camera height above the ground, tilt below the horizon, and the controller's d_exp.
    Camera { height_m: f64, pitch_down_deg: f64, d_exp_m: f64 },
    /// The vehicle's velocity response time constant.
    VelocityTau { s: f64 },
    /// Detection latency (boxes delivered late, stamped with their capture time).
    Latency { s: f64 },
}

fn num(x: f64) -> String {
    let s = format!("{x}");
    s.strip_suffix(".0").map(str::to_owned).unwrap_or(s)
}

impl Condition {
    /// Short name, used in cell names (`figure8:noise-5px`).
    pub fn label(&self) -> String {
        match *self {
            Condition::Base => "base".into(),
            Condition::EdgeNoise { px } => format!("noise-{}px", num(px)),
            Condition::Dropout { fraction } => format!("dropout-{}%", num((fraction * 100.0).round())),
            Condition::Blackouts { s } => format!("blackout-{}s", num(s)),
            Condition::DropoutBlackouts { fraction, s } => format!("dropout-{}%+blackout-{}s", num((fraction * 100.0).round()), num(s)),
            Condition::TargetScale { k } => format!("size-x{}", num(k)),
            Condition::Camera { height_m, pitch_down_deg, d_exp_m } => {
                format!("cam-{}m-{}deg-d{}", num(height_m), num(pitch_down_deg), num(d_exp_m))
            }
            Condition::VelocityTau { s } => format!("tau-{}s", num(s)),
            Condition::Latency { s } => format!("latency-{}ms", num((s * 1e3).round())),
        }
    }

    /// The scenario with this condition applied, and the detection latency (s).
    pub fn apply(&self, base: &Scenario) -> (Scenario, f64) {
        let mut s = base.clone();
        let mut latency_s = 0.0;
        let blackouts = |s: &mut Scenario, d: f64| {
            s.detector.occlusions.clear();
            s.detector.random_occlusions = Some(RandomOcclusions { start_s: 8.0, gap_s: [6.0, 10.0], duration_s: [d, d] });
        };
        match *self {
            Condition::Base => {}
            Condition::EdgeNoise { px } => s.detector.edge_noise_px = px,
            Condition::Dropout { fraction } => s.detector.dropout = fraction,
            Condition::Blackouts { s: d } => blackouts(&mut s, d),
            Condition::DropoutBlackouts { fraction, s: d } => {
                s.detector.dropout = fraction;
                blackouts(&mut s, d);
            }
            Condition::TargetScale { k } => {
                s.target.length_m *= k;
                s.target.width_m *= k;
                s.target.height_m *= k;
            }
            Condition::Camera { height_m, pitch_down_deg, d_exp_m } => {
                let level = pitch_down_deg == 0.0;
                let same = level && s.mount.pitch_up_deg == 0.0 && s.controller.d_exp_m == d_exp_m && {
                    let p = s.vehicle.position_ned_m;
                    (s.target.ground_d_m - p[2] - height_m).abs() < 1e-9
                };
                if !same {
                    // The estimator frame keeps the mount's tilt (`R_nv = Rz(yaw) R_bc`), so
                    // the controller's x3* = 1/d_exp is a depth along the tilted axis and x2* = 0
                    // puts the target on it: d_exp is the range along the camera's axis, and
                    // the vehicle settles where the target is seen on the axis.
                    s.mount.pitch_up_deg = -pitch_down_deg;
                    s.controller.d_exp_m = d_exp_m;
                    // Start `height_m` above the ground at range d_exp from the target's centre,
                    // on the start bearing from the target to the vehicle.
                    let t = s.target.position_ne_m;
                    let p = s.vehicle.position_ned_m;
                    let (dn, de) = (p[0] - t[0], p[1] - t[1]);
                    let r = (dn * dn + de * de).sqrt().max(1e-9);
                    let above_centre_m = height_m - 0.5 * s.target.height_m;
                    let horizontal_m = (d_exp_m * d_exp_m - above_centre_m * above_centre_m).max(0.0).sqrt();
                    s.vehicle.position_ned_m = [t[0] + dn / r * horizontal_m, t[1] + de / r * horizontal_m, s.target.ground_d_m - height_m];
                }
            }
            Condition::VelocityTau { s: tau } => s.vehicle.velocity_tau_s = tau,
            Condition::Latency { s: l } => latency_s = l,
        }
        (s, latency_s)
    }
}

/// The conditions of the grid, in table order.
pub fn conditions() -> Vec<Condition> {
    let mut c = vec![Condition::Base];
    c.extend([0.5, 1.0, 2.0, 3.0, 5.0, 8.0].map(|px| Condition::EdgeNoise { px }));
    c.extend([0.0, 0.2, 0.4].map(|fraction| Condition::Dropout { fraction }));
    c.extend([1.0, 2.0, 4.0].map(|s| Condition::Blackouts { s }));
    c.push(Condition::DropoutBlackouts { fraction: 0.4, s: 4.0 });
    c.extend([0.7, 1.3].map(|k| Condition::TargetScale { k }));
    c.extend([(1.0, 0.0, 5.5), (6.0, 30.0, 12.0), (20.0, 45.0, 25.0)].map(|(height_m, pitch_down_deg, d_exp_m)| Condition::Camera {
        height_m,
        pitch_down_deg,
        d_exp_m,
    }));
    c.extend([0.3, 0.8].map(|s| Condition::VelocityTau { s }));
    c.extend([0.0, 0.08].map(|s| Condition::Latency { s }));
    c
}

/// One cell of the grid: a scenario with a condition, ready to run.
#[derive(Debug, Clone)]
pub struct Cell {
    /// `scenario:condition`.
    pub name: String,
    pub scenario_name: String,
    pub condition: Condition,
    pub scenario: Scenario,
    pub latency_s: f64,
}

/// The grid's cells whose name contains `filter` (all with `None`), scenarios cut to
/// `duration_cap_s`. Conditions that leave a scenario unchanged are its `base` cell.
pub fn grid(filter: Option<&str>, duration_cap_s: f64) -> Result<Vec<Cell>, crate::sim::scenario::ScenarioError> {
    grid_with(filter, duration_cap_s, None)
}

/// Lays `overlay` over a TOML table, key by key (tables merge, other values replace).
fn merge(into: &mut toml::Table, overlay: &toml::Table) {
    for (k, v) in overlay {
        match (into.get_mut(k), v) {
            (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
            _ => {
                into.insert(k.clone(), v.clone());
            }
        }
    }
}

/// [`grid`] with a candidate tuning laid over every scenario before its condition is applied:
/// `tuning` holds only `[estimator]` and `[controller]` tables (merged key by key into the
/// scenario's), so that a configuration can be measured over the whole envelope before it
/// becomes the default.
pub fn grid_with(filter: Option<&str>, duration_cap_s: f64, tuning: Option<&toml::Table>) -> Result<Vec<Cell>, crate::sim::scenario::ScenarioError> {
    use crate::sim::scenario::{ScenarioError, BUILTIN};
    if let Some(t) = tuning {
        if let Some(k) = t.keys().find(|k| *k != "estimator" && *k != "controller") {
            let source = crate::config::ConfigError::new(k.clone(), "a tuning file holds only [estimator] and [controller]");
            return Err(ScenarioError::Config { what: "--tuning".into(), errors: source.into() });
        }
    }
    let mut cells = Vec::new();
    for name in SCENARIOS {
        let (mut base, _) = match tuning {
            None => Scenario::load(name)?,
            Some(t) => {
                let text = BUILTIN.iter().find(|(n, _)| n == name).map(|(_, text)| *text).expect("a built-in");
                let config = |errors| ScenarioError::Config { what: format!("`{name}` with --tuning"), errors };
                let mut doc: toml::Table = text.parse().map_err(|e: toml::de::Error| config(crate::config::ConfigError::new(*name, e.to_string()).into()))?;
                merge(&mut doc, t);
                let merged = toml::to_string(&doc).expect("a table prints");
                (Scenario::parse(&merged, name).map_err(config)?, crate::sim::scenario::Source::Builtin(name))
            }
        };
        base.duration_s = base.duration_s.min(duration_cap_s);
        for cond in conditions() {
            let (scenario, latency_s) = cond.apply(&base);
            if cond != Condition::Base && scenario == base && latency_s == 0.0 {
                continue;
            }
            let cell_name = format!("{name}:{}", cond.label());
            if filter.is_some_and(|f| !cell_name.contains(f)) {
                continue;
            }
            cells.push(Cell { name: cell_name, scenario_name: (*name).to_owned(), condition: cond, scenario, latency_s });
        }
    }
    Ok(cells)
}

/// The envelope's figures of one run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RunFigures {
    pub seed: u64,
    pub in_view_pct: f64,
    pub pos_mean_pct: f64,
    pub pos_p95_pct: f64,
    pub vel_rmse: f64,
    pub anees: f64,
    pub resets_outside: f64,
    pub reacquired_pct: f64,
    pub min_range: f64,
    pub max_tilt_deg: f64,
}

impl RunFigures {
    pub fn of(out: &RunOutput) -> Self {
        let m = &out.metrics;
        let inside = |t: f64| out.occlusions.iter().any(|&(a, b)| t >= a && t < b + BLACKOUT_GRACE_S);
        let resets_outside = out.reset_times_s.iter().filter(|&&t| !inside(t)).count();
        let d_exp = out.setup.controller.d_exp_m;
        let min_range = out.samples.iter().map(|s| (s.truth_centre_ned_m - s.r_c_ned_m).norm()).fold(f64::INFINITY, f64::min) / d_exp;
        Self {
            seed: m.seed,
            in_view_pct: m.in_fov_pct,
            pos_mean_pct: m.pos_err_pct_mean,
            pos_p95_pct: m.pos_err_pct_p95,
            vel_rmse: m.vel_rmse,
            anees: m.anees,
            resets_outside: resets_outside as f64,
            reacquired_pct: if m.occlusions == 0 { f64::NAN } else { 100.0 * m.reacquired as f64 / m.occlusions as f64 },
            min_range,
            max_tilt_deg: m.max_tilt_deg,
        }
    }
}

/// Which way a figure is better.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Better {
    Higher,
    Lower,
}

/// One column of the table and the heat map.
#[derive(Debug, Clone, Copy)]
pub struct Column {
    pub key: &'static str,
    pub header: &'static str,
    pub better: Better,
    /// The target the summary judges (worst seed), if any.
    pub target: Option<f64>,
    pub digits: usize,
    pub get: fn(&RunFigures) -> f64,
}

/// The ANEES target: twice the upper edge of χ²(6)'s 95 % band.
pub fn anees_target() -> f64 {
    2.0 * chi2_band_95(6).1
}

/// The columns, in order.
pub fn columns() -> [Column; 9] {
    [
        Column { key: "in_view_pct", header: "view%", better: Better::Higher, target: Some(99.0), digits: 1, get: |f| f.in_view_pct },
        Column { key: "pos_mean_pct", header: "pos%", better: Better::Lower, target: Some(2.0), digits: 2, get: |f| f.pos_mean_pct },
        Column { key: "pos_p95_pct", header: "p95%", better: Better::Lower, target: Some(5.0), digits: 2, get: |f| f.pos_p95_pct },
        Column { key: "vel_rmse", header: "vel", better: Better::Lower, target: Some(0.30), digits: 3, get: |f| f.vel_rmse },
        Column { key: "anees", header: "ANEES", better: Better::Lower, target: Some(anees_target()), digits: 1, get: |f| f.anees },
        Column { key: "resets_outside", header: "resets", better: Better::Lower, target: Some(0.0), digits: 0, get: |f| f.resets_outside },
        Column { key: "reacquired_pct", header: "reacq%", better: Better::Higher, target: None, digits: 0, get: |f| f.reacquired_pct },
        Column { key: "min_range", header: "minR/d", better: Better::Higher, target: Some(0.5), digits: 2, get: |f| f.min_range },
        Column { key: "max_tilt_deg", header: "tilt°", better: Better::Lower, target: None, digits: 1, get: |f| f.max_tilt_deg },
    ]
}

impl Column {
    /// The target in a cell of class `k` (module doc, "Targets"): the column's own, but
    /// looser where long blackouts make the prediction part of the judged track, tighter
    /// for the velocity of a steady target, and a re-acquisition target where there are
    /// blackouts.
    pub fn target_in(&self, k: &CellClass) -> Option<f64> {
        match self.key {
            "pos_mean_pct" if k.long_blackouts => Some(3.0),
            "pos_p95_pct" if k.long_blackouts => Some(15.0),
            "vel_rmse" if k.long_blackouts => Some(0.5),
            "vel_rmse" if k.steady_target => Some(0.15),
            "reacquired_pct" if k.blackouts => Some(100.0),
            _ => self.target,
        }
    }

    /// Whether `v` meets the column's own target.
    pub fn meets(&self, v: f64) -> bool {
        self.meets_target(v, self.target)
    }

    /// Whether `v` meets `target` (true without one; a NaN fails one, except a
    /// `reacquired_pct` NaN, which means no blackout ended).
    pub fn meets_target(&self, v: f64, target: Option<f64>) -> bool {
        match (target, self.better) {
            (None, _) => true,
            (Some(_), _) if v.is_nan() && self.key == "reacquired_pct" => true,
            (Some(t), Better::Higher) => v >= t,
            (Some(t), Better::Lower) => v <= t,
        }
    }

    /// The worse of two values (a NaN is worst, except for `reacquired_pct`, whose NaN means
    /// "no blackouts").
    fn worse(&self, a: f64, b: f64) -> f64 {
        if self.key == "reacquired_pct" {
            if a.is_nan() {
                return b;
            }
            if b.is_nan() {
                return a;
            }
        } else if a.is_nan() || b.is_nan() {
            return f64::NAN;
        }
        match self.better {
            Better::Higher => a.min(b),
            Better::Lower => a.max(b),
        }
    }

    /// How far `v` is from the target, ≥ 0 (0: met; 1: about twice as far off as allowed;
    /// ∞ for a NaN). `None` for a column without a target.
    pub fn badness(&self, v: f64) -> Option<f64> {
        self.badness_against(v, self.target)
    }

    /// [`Column::badness`] against `target` (a cell's own, [`Column::target_in`]).
    pub fn badness_against(&self, v: f64, target: Option<f64>) -> Option<f64> {
        let t = target?;
        if self.meets_target(v, target) {
            return Some(0.0);
        }
        if v.is_nan() {
            return Some(f64::INFINITY);
        }
        Some(match (self.key, self.better) {
            // 10 points of view per step.
            ("in_view_pct" | "reacquired_pct", _) => (t - v) / 10.0,
            ("resets_outside", _) => (1.0 + v).log2(),
            (_, Better::Lower) => (v / t).log2(),
            (_, Better::Higher) => (t / v.max(1e-9)).log2(),
        })
    }
}

/// A cell's runs, worst seed and mean.
#[derive(Debug, Clone, Serialize)]
pub struct CellResult {
    pub name: String,
    pub scenario: String,
    pub condition: Condition,
    /// The condition's label.
    pub label: String,
    pub latency_s: f64,
    pub duration_s: f64,
    pub runs: Vec<RunFigures>,
    /// Per column, the worst seed's value.
    pub worst: std::collections::BTreeMap<&'static str, f64>,
    /// Per column, the mean over the seeds.
    pub mean: std::collections::BTreeMap<&'static str, f64>,
    /// The 95 % band of the seeds' mean ANEES (χ²(6M)/M).
    pub anees_band: (f64, f64),
    /// What about the cell changes its targets.
    pub class: CellClass,
    /// Per column with one, the cell's target ([`Column::target_in`]).
    pub targets: std::collections::BTreeMap<&'static str, f64>,
    /// Columns whose target the worst seed misses.
    pub misses: Vec<&'static str>,
    pub meets_targets: bool,
}

impl CellResult {
    /// The cell's target for a column (`None` if it has none here).
    pub fn target(&self, c: &Column) -> Option<f64> {
        self.targets.get(c.key).copied()
    }

    /// Whether the worst seed meets the cell's target for a column.
    pub fn meets(&self, c: &Column) -> bool {
        c.meets_target(self.worst[c.key], self.target(c))
    }

    fn new(cell: &Cell, runs: Vec<RunFigures>) -> Self {
        let mut worst = std::collections::BTreeMap::new();
        let mut mean = std::collections::BTreeMap::new();
        let mut misses = Vec::new();
        let class = CellClass::of(&cell.scenario_name, &cell.scenario);
        let mut targets = std::collections::BTreeMap::new();
        for c in columns() {
            let target = c.target_in(&class);
            if let Some(t) = target {
                targets.insert(c.key, t);
            }
            let vals: Vec<f64> = runs.iter().map(c.get).collect();
            let w = vals.iter().copied().reduce(|a, b| c.worse(a, b)).unwrap_or(f64::NAN);
            let finite: Vec<f64> = vals.iter().copied().filter(|v| !v.is_nan()).collect();
            let m = if c.key == "reacquired_pct" && !finite.is_empty() {
                finite.iter().sum::<f64>() / finite.len() as f64
            } else {
                vals.iter().sum::<f64>() / vals.len().max(1) as f64
            };
            if !c.meets_target(w, target) {
                misses.push(c.key);
            }
            worst.insert(c.key, w);
            mean.insert(c.key, m);
        }
        Self {
            name: cell.name.clone(),
            scenario: cell.scenario_name.clone(),
            condition: cell.condition,
            label: cell.condition.label(),
            latency_s: cell.latency_s,
            duration_s: cell.scenario.duration_s,
            anees_band: anees_band(runs.len()),
            meets_targets: misses.is_empty(),
            class,
            targets,
            misses,
            runs,
            worst,
            mean,
        }
    }
}

/// Runs every cell over every seed on `threads` threads; `done` is called after each run.
/// The result is in cell order and does not depend on `threads`.
pub fn run_grid(cells: &[Cell], seeds: &[u64], threads: usize, done: &(dyn Fn() + Sync)) -> Result<Vec<CellResult>, RunError> {
    let jobs: Vec<(usize, u64)> = cells.iter().enumerate().flat_map(|(i, _)| seeds.iter().map(move |&s| (i, s))).collect();
    let results: Mutex<Vec<Option<Result<RunFigures, RunError>>>> = Mutex::new((0..jobs.len()).map(|_| None).collect());
    let next = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1).min(jobs.len().max(1)) {
            scope.spawn(|| loop {
                let j = next.fetch_add(1, Ordering::Relaxed);
                let Some(&(i, seed)) = jobs.get(j) else { break };
                let cell = &cells[i];
                let variant = Variant { seed: Some(seed), latency_s: cell.latency_s, ..Variant::default() };
                let r = run(&cell.scenario, &variant, &mut |_| {}).map(|out| RunFigures::of(&out));
                results.lock().expect("no thread panicked holding it")[j] = Some(r);
                done();
            });
        }
    });
    let mut per_cell: Vec<Vec<RunFigures>> = vec![Vec::new(); cells.len()];
    for ((i, _), r) in jobs.iter().zip(results.into_inner().expect("threads joined")) {
        per_cell[*i].push(r.expect("every job ran")?);
    }
    Ok(cells.iter().zip(per_cell).map(|(c, runs)| CellResult::new(c, runs)).collect())
}

/// The worst cell of one column.
#[derive(Debug, Clone, Serialize)]
pub struct Worst {
    pub metric: &'static str,
    pub cell: String,
    pub value: f64,
}

/// The summary line.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub cells: usize,
    pub runs: usize,
    pub meeting_targets: usize,
    /// Per column with a target, the cells whose worst seed meets their target.
    pub meeting_by_metric: std::collections::BTreeMap<&'static str, usize>,
    pub worst: Vec<Worst>,
    /// The columns' own targets; a cell's may differ (`CellResult::targets`).
    pub targets: std::collections::BTreeMap<&'static str, f64>,
}

pub fn summarise(results: &[CellResult]) -> Summary {
    let mut meeting_by_metric = std::collections::BTreeMap::new();
    let mut targets = std::collections::BTreeMap::new();
    let mut worst = Vec::new();
    for c in columns() {
        if let Some(t) = c.target {
            targets.insert(c.key, t);
        }
        if results.iter().any(|r| r.target(&c).is_some()) {
            meeting_by_metric.insert(c.key, results.iter().filter(|r| r.meets(&c)).count());
        }
        let mut best: Option<(&CellResult, f64)> = None;
        for r in results {
            let v = r.worst[c.key];
            if c.key == "reacquired_pct" && v.is_nan() {
                continue;
            }
            best = match best {
                None => Some((r, v)),
                Some((br, bv)) => {
                    let w = c.worse(bv, v);
                    // Keep the first on ties (a NaN stays with the first NaN).
                    if (w.is_nan() && !bv.is_nan()) || (!w.is_nan() && w != bv) { Some((r, v)) } else { Some((br, bv)) }
                }
            };
        }
        if let Some((r, v)) = best {
            worst.push(Worst { metric: c.key, cell: r.name.clone(), value: v });
        }
    }
    Summary {
        cells: results.len(),
        runs: results.iter().map(|r| r.runs.len()).sum(),
        meeting_targets: results.iter().filter(|r| r.meets_targets).count(),
        meeting_by_metric,
        worst,
        targets,
    }
}

/// A value for the table and the heat map (`–` for NaN).
pub fn fmt(c: &Column, v: f64) -> String {
    if v.is_nan() {
        "–".into()
    } else if v.is_infinite() {
        "∞".into()
    } else if v.abs() >= 1e5 {
        format!("{v:.1e}")
    } else {
        format!("{v:.*}", c.digits)
    }
}

/// The colour of a square: green when the target is met, then yellow → red as the badness
/// grows to 3 (8× the allowed value for most columns); grey without a target.
pub fn colour(badness: Option<f64>) -> String {
    match badness {
        None => "#e0e0e0".into(),
        Some(b) if b <= 0.0 => "#7cc47f".into(),
        Some(b) => {
            let t = (b / 3.0).clamp(0.0, 1.0);
            // #ffe066 → #d7301f
            let lerp = |a: f64, z: f64| (a + (z - a) * t).round() as u8;
            format!("#{:02x}{:02x}{:02x}", lerp(255.0, 215.0), lerp(224.0, 48.0), lerp(102.0, 31.0))
        }
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// The heat map: one row per cell, one column per metric, each square coloured by how far the
/// worst seed is from the target and labelled with the worst seed's value.
pub fn heat_map(results: &[CellResult]) -> String {
    let cols = columns();
    let (name_w, sq_w, sq_h, top) = (300.0, 64.0, 18.0, 40.0);
    let width = name_w + sq_w * (cols.len() as f64 + 1.0) + 10.0;
    let height = top + sq_h * results.len() as f64 + 30.0;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{width}\" height=\"{height}\" font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    s.push_str("<text x=\"4\" y=\"14\" font-size=\"13\">boxtrack envelope: worst seed per cell (green: meets the cell's target; yellow→red: further off; grey: no target; header: the column's own target, which long blackouts loosen and a steady target tightens)</text>\n");
    for (j, c) in cols.iter().enumerate() {
        let x = name_w + sq_w * j as f64 + sq_w / 2.0;
        let t = c.target.map(|t| format!("{}{}", if c.better == Better::Higher { "≥" } else { "≤" }, fmt(c, t))).unwrap_or_default();
        s.push_str(&format!("<text x=\"{x}\" y=\"{}\" text-anchor=\"middle\">{}</text>\n", top - 16.0, xml_escape(c.header)));
        s.push_str(&format!("<text x=\"{x}\" y=\"{}\" text-anchor=\"middle\" fill=\"#555\">{}</text>\n", top - 4.0, xml_escape(&t)));
    }
    let ok_x = name_w + sq_w * cols.len() as f64 + sq_w / 2.0;
    s.push_str(&format!("<text x=\"{ok_x}\" y=\"{}\" text-anchor=\"middle\">all</text>\n", top - 16.0));
    for (i, r) in results.iter().enumerate() {
        let y = top + sq_h * i as f64;
        s.push_str(&format!("<text x=\"4\" y=\"{}\">{}</text>\n", y + sq_h - 5.0, xml_escape(&r.name)));
        for (j, c) in cols.iter().enumerate() {
            let v = r.worst[c.key];
            let x = name_w + sq_w * j as f64;
            s.push_str(&format!(
                "<rect x=\"{x}\" y=\"{y}\" width=\"{sq_w}\" height=\"{sq_h}\" fill=\"{}\" stroke=\"white\"/><text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>\n",
                colour(c.badness_against(v, r.target(c))),
                x + sq_w / 2.0,
                y + sq_h - 5.0,
                xml_escape(&fmt(c, v))
            ));
        }
        let x = name_w + sq_w * cols.len() as f64;
        let (fill, text) = if r.meets_targets { ("#7cc47f", "yes") } else { ("#d7301f", "no") };
        s.push_str(&format!(
            "<rect x=\"{x}\" y=\"{y}\" width=\"{sq_w}\" height=\"{sq_h}\" fill=\"{fill}\" stroke=\"white\"/><text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{text}</text>\n",
            x + sq_w / 2.0,
            y + sq_h - 5.0
        ));
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_names_are_unique_and_unchanged_conditions_are_the_base_cell() {
        let cells = grid(None, 40.0).unwrap();
        let mut names: Vec<&str> = cells.iter().map(|c| c.name.as_str()).collect();
        let n = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), n, "duplicate cell names");
        // paper: 2 px, τ 0.3, latency 0 and the 1-m level camera are its base.
        for dup in ["paper:noise-2px", "paper:tau-0.3s", "paper:latency-0ms", "paper:cam-1m-0deg-d5.5"] {
            assert!(!names.contains(&dup), "{dup}");
        }
        for want in ["paper:base", "figure8:noise-5px", "u-turn:noise-5px", "pedestrian:latency-80ms", "head-on:cam-20m-45deg-d25"] {
            assert!(names.contains(&want), "{want}");
        }
        assert!(cells.iter().all(|c| c.scenario.duration_s <= 40.0));
    }

    #[test]
    fn conditions_change_only_what_they_say() {
        let (base, _) = Scenario::load("paper").unwrap();
        let (s, _) = Condition::EdgeNoise { px: 5.0 }.apply(&base);
        assert_eq!(s.detector.edge_noise_px, 5.0);
        assert_eq!(s.estimator, base.estimator, "the estimator is told nothing");
        let (s, _) = Condition::TargetScale { k: 1.3 }.apply(&base);
        assert!((s.target.length_m - 1.3 * base.target.length_m).abs() < 1e-12);
        assert_eq!(s.estimator.target, base.estimator.target);
        let (s, _) = Condition::Camera { height_m: 6.0, pitch_down_deg: 30.0, d_exp_m: 12.0 }.apply(&base);
        assert_eq!(s.mount.pitch_up_deg, -30.0);
        let p = s.vehicle.position_ned_m;
        assert_eq!(p[2], -6.0);
        assert!(((p[0].powi(2) + (6.0 - 0.75f64).powi(2)).sqrt() - 12.0).abs() < 1e-9, "{p:?}");
        assert_eq!(s.controller.d_exp_m, 12.0);
        let (_, l) = Condition::Latency { s: 0.08 }.apply(&base);
        assert_eq!(l, 0.08);
    }

    #[test]
    fn a_cells_conditions_set_its_targets() {
        let cells = grid(None, 40.0).unwrap();
        let targets = |name: &str| {
            let cell = cells.iter().find(|c| c.name == name).unwrap_or_else(|| panic!("{name}"));
            let k = CellClass::of(&cell.scenario_name, &cell.scenario);
            let t = |key: &str| columns().iter().find(|c| c.key == key).unwrap().target_in(&k);
            (t("pos_mean_pct"), t("pos_p95_pct"), t("vel_rmse"), t("reacquired_pct"))
        };
        assert_eq!(targets("paper:base"), (Some(2.0), Some(5.0), Some(0.15), None));
        assert_eq!(targets("paper:noise-8px"), (Some(2.0), Some(5.0), Some(0.30), None));
        assert_eq!(targets("paper:blackout-1s"), (Some(2.0), Some(5.0), Some(0.15), Some(100.0)));
        assert_eq!(targets("paper:blackout-2s"), (Some(3.0), Some(15.0), Some(0.5), Some(100.0)));
        assert_eq!(targets("figure8:dropout-40%+blackout-4s"), (Some(3.0), Some(15.0), Some(0.5), Some(100.0)));
        // occlusions' own blackouts are 2-3 s.
        assert_eq!(targets("occlusions:base"), (Some(3.0), Some(15.0), Some(0.5), Some(100.0)));
        assert_eq!(targets("u-turn:base"), (Some(2.0), Some(5.0), Some(0.30), None));
        let vel = columns()[3];
        assert!(vel.meets_target(0.2, Some(0.3)) && !vel.meets_target(0.2, Some(0.15)));
        let reacq = columns()[6];
        assert!(reacq.meets_target(f64::NAN, Some(100.0)), "no blackout ended: nothing to re-acquire");
        assert!(!reacq.meets_target(50.0, Some(100.0)));
        assert_eq!(reacq.badness_against(90.0, Some(100.0)), Some(1.0));
    }

    #[test]
    fn badness_and_worst() {
        let c = columns();
        assert_eq!(c[0].badness(99.5), Some(0.0));
        assert_eq!(c[3].badness(0.6), Some(1.0));
        assert_eq!(c[3].badness(f64::NAN), Some(f64::INFINITY));
        assert!(c[3].worse(0.1, f64::NAN).is_nan());
        assert_eq!(c[6].worse(f64::NAN, 50.0), 50.0);
        assert_eq!(c[7].worse(0.4, 0.9), 0.4);
    }
}
