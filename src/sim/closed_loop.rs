//! The closed loop, in-process: world → detector → estimator → controller → envelope →
//! vehicle, one pass per control tick, deterministic for a seed.
//!
//! Owns: the order of operations of a simulated run and the variant switches the command
//! line offers (frame, adaptive or constant Q, Q0 scale, DOF set, shape model). Must never:
//! change the estimator or controller behind their public interfaces — what runs here is
//! what `run` flies.
//!
//! # One tick at time t (control rate; a camera frame every `control_hz / camera_hz` ticks)
//! 1. Truth: the target's state at t, the vehicle's state at t (the capture pose).
//! 2. On a frame, the detector's result through the real camera at that pose.
//! 3. `TargetEstimator::step(t, vehicle, box)` — without a box (dropout, occlusion, lost,
//!    or a tick between frames) the same step runs on prediction and the camera position.
//! 4. With an estimate, `Ibvs::command` then `Envelope::limit`; without one (before the first
//!    box, or after the filter dropped its state), `Envelope::hold`. Setpoints never stop.
//! 5. The vehicle follows the setpoint for one tick of physics sub-steps.

use std::time::Instant;

use nalgebra::Vector3;

use crate::config::ConfigError;
use crate::controller::{ControllerConfig, DofSet, Envelope, EnvelopeConfig, Ibvs, Setpoint};
use crate::estimator::config::Shape;
use crate::estimator::{EstimatorConfig, Fusion, TargetEstimator};
use crate::geometry::Frame;
use crate::sim::metrics::{nees_block, nees_world, summarise, true_state, Metrics, Sample};
use crate::sim::scenario::Scenario;
use crate::sim::vehicle::Multirotor;
use crate::sim::world::{CameraPose, Detector, TargetBody};

/// Variants of a run, on top of the scenario's own configuration.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Variant {
    /// Seed (None: the scenario's).
    pub seed: Option<u64>,
    /// Estimator frame (None: the scenario's `[estimator] frame`).
    pub frame: Option<Frame>,
    /// Turn adaptive Q off (constant Q = Q0).
    pub constant_q: bool,
    /// Scale Q0 by this factor (None: 1).
    pub q0_scale: Option<f64>,
    /// Controller DOF set (None: the scenario's).
    pub dofs: Option<DofSet>,
    /// Estimator target shape model (None: the scenario's).
    pub shape: Option<Shape>,
    /// Reverse the sign of the viewing-angle law (it must then fail; tests only).
    pub reverse_angle_law: bool,
}

impl Variant {
    /// A short label, e.g. `adaptive-Q level` or `constant-Q camera ×100`.
    pub fn label(&self, est: &EstimatorConfig) -> String {
        let q = if est.adaptive_q.enabled { "adaptive-Q" } else { "constant-Q" };
        let frame = match est.frame {
            Frame::Level => "level",
            Frame::Camera => "camera",
        };
        let mut s = format!("{q} {frame}");
        if let Some(k) = self.q0_scale.filter(|k| *k != 1.0) {
            s.push_str(&format!(" Q0×{k}"));
        }
        s
    }
}

/// The configurations a run uses, after applying a variant to a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Setup {
    pub seed: u64,
    pub estimator: EstimatorConfig,
    pub controller: ControllerConfig,
    pub envelope: EnvelopeConfig,
    pub reverse_angle_law: bool,
}

impl Setup {
    pub fn new(scenario: &Scenario, v: &Variant) -> Result<Self, ConfigError> {
        let mut estimator = scenario.estimator;
        let mut controller = scenario.controller;
        if let Some(f) = v.frame {
            estimator.frame = f;
        }
        if v.constant_q {
            estimator.adaptive_q.enabled = false;
        }
        if let Some(k) = v.q0_scale {
            ConfigError::positive("", "q0_scale", k)?;
            for q in estimator.q0_diag.iter_mut() {
                *q *= k;
            }
        }
        if let Some(s) = v.shape {
            estimator.target.shape = s;
        }
        if let Some(d) = v.dofs {
            controller.dofs = d;
        }
        Ok(Self {
            seed: v.seed.unwrap_or(scenario.seed),
            estimator,
            controller,
            envelope: scenario.envelope,
            reverse_angle_law: v.reverse_angle_law,
        })
    }

    /// The horizontal distance from the camera to the target's centre that the controller
    /// aims for: `d_exp` to the estimator's reference point, plus that point's offset from the
    /// centre (the flat model's point is the near side's centre).
    pub fn desired_distance_m(&self) -> f64 {
        let offset = match self.estimator.target.shape {
            Shape::Flat => 0.5 * self.estimator.target.width_m,
            Shape::Box => 0.0,
        };
        self.controller.d_exp_m + offset
    }
}

/// Everything a run produced.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub setup: Setup,
    pub samples: Vec<Sample>,
    pub metrics: Metrics,
    pub occlusions: Vec<(f64, f64)>,
}

/// Errors that stop a run before it starts.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
}

/// Runs a scenario to its end. `progress` is called now and then with the fraction done.
pub fn run(scenario: &Scenario, variant: &Variant, progress: &mut dyn FnMut(f64)) -> Result<RunOutput, RunError> {
    let wall = Instant::now();
    let setup = Setup::new(scenario, variant)?;
    let mount = scenario.mount.mount();
    let k = scenario.camera;
    let mut estimator = TargetEstimator::new(setup.estimator, k, mount)?;
    let mut ibvs = Ibvs::new(setup.controller)?;
    if setup.reverse_angle_law {
        ibvs = ibvs.with_reversed_angle_law();
    }
    let mut envelope = Envelope::new(setup.envelope)?;
    let trajectory = scenario.trajectory();
    let size = scenario.target.size();
    let ground_d = scenario.target.ground_d_m;
    let mut detector = Detector::new(scenario.detector.clone(), k, setup.seed, scenario.duration_s);
    let mut vehicle = Multirotor::new(scenario.vehicle.clone());
    let start = scenario.vehicle.position_ned_m;
    // Altitude and geofence are relative to the ground under the start point.
    let home_ned_m = Vector3::new(start[0], start[1], ground_d);
    let d_des_m = setup.desired_distance_m();
    let flat_half_width_m = (setup.estimator.target.shape == Shape::Flat).then_some(0.5 * setup.estimator.target.width_m);

    let rates = &scenario.rates;
    let dt_s = 1.0 / rates.control_hz;
    let ticks_per_frame = rates.ticks_per_frame() as usize;
    let substeps = rates.physics_substeps;
    let dt_phys_s = dt_s / substeps as f64;
    let n_ticks = (scenario.duration_s * rates.control_hz).round() as usize;
    let (w, h) = (k.width_px as f64, k.height_px as f64);
    let mut samples = Vec::with_capacity(n_ticks);
    let report_every = (n_ticks / 100).max(1);

    for tick in 0..n_ticks {
        let t_s = tick as f64 * dt_s;
        let vs = vehicle.state();
        let target = TargetBody::new(&trajectory.state_at(t_s), &size, ground_d);
        let cam = CameraPose::of(&vs, &mount);
        let is_frame = tick % ticks_per_frame == 0;
        let detection = is_frame.then(|| detector.detect(t_s, &target, &cam));
        let bbox = detection.and_then(|d| d.bbox);
        let report = estimator.step(t_s, &vs, bbox.as_ref());
        let nis = match report.map(|r| r.fusion) {
            Ok(Fusion::Fused { nis } | Fusion::BoxRejected { nis }) => Some((nis, 3)),
            _ => None,
        };
        let est = estimator.estimate();
        let (setpoint, psi_rad) = match &est {
            Some(e) => {
                let out = ibvs.command(e, &vs);
                (envelope.limit(out.setpoint, &vs, home_ned_m, dt_s).setpoint, out.psi_rad)
            }
            None => (envelope.hold(&vs, home_ned_m, dt_s).setpoint, None),
        };
        let true_box = detection.and_then(|d| d.true_box);
        let truth = est.and_then(|e| true_state(&e, &target.centre_ned_m, &target.v_ned_mps, &cam.r_c_ned_m, flat_half_width_m).map(|x| (e, x)));
        samples.push(Sample {
            t_s,
            is_frame,
            outcome: detection.map(|d| d.outcome),
            true_box,
            full_view: true_box.is_some_and(|b| b.x0 >= 0.0 && b.y0 >= 0.0 && b.x1 <= w && b.y1 <= h),
            bbox,
            truth_centre_ned_m: target.centre_ned_m,
            truth_v_ned_mps: target.v_ned_mps,
            vehicle: vs,
            r_c_ned_m: cam.r_c_ned_m,
            est_r_ned_m: est.map(|e| e.r_q_ned_m),
            est_v_ned_mps: est.map(|e| e.v_q_ned_mps),
            nees: truth.and_then(|(e, x)| nees_world(&e, &x)),
            nees9: truth.and_then(|(e, x)| nees_block::<9>(&e, &x, 0)),
            nees_feat: truth.and_then(|(e, x)| nees_block::<3>(&e, &x, 0)),
            nis,
            setpoint,
            psi_rad,
            d_des_m,
            q_vel: est.map(|e| e.q_diag[crate::estimator::idx::VEL]),
        });
        step_vehicle(&mut vehicle, &setpoint, substeps, dt_phys_s);
        if tick % report_every == 0 {
            progress(tick as f64 / n_ticks as f64);
        }
    }
    progress(1.0);

    let occlusions = detector.occlusions().to_vec();
    let mut metrics = summarise(&samples, scenario.metrics.settle_s, &occlusions);
    let c = estimator.counters();
    metrics.estimator_resets = c.resets_gap + c.resets_coast + c.resets_numerical + c.reinit_rejected;
    metrics.scenario = scenario.name.clone();
    metrics.seed = setup.seed;
    metrics.wall_s = wall.elapsed().as_secs_f64();
    Ok(RunOutput { setup, samples, metrics, occlusions })
}

fn step_vehicle(vehicle: &mut Multirotor, sp: &Setpoint, substeps: u32, dt_s: f64) {
    for _ in 0..substeps {
        vehicle.step(sp, dt_s);
    }
}
