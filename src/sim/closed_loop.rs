//! The closed loop, in-process: world → detector → the flight core → vehicle, one pass per
//! control tick, deterministic for a seed.
//!
//! Owns: the order of operations of a simulated run, the simulated autopilot's messages and
//! the operator's handover, and the variant switches the command line offers (frame,
//! adaptive or constant Q, Q0 scale, DOF set, shape model). Must never: decide anything the
//! flight core decides — selection, gating, coasting, lost, holds, limits: this module
//! drives `flight::FlightCore`, the very object `run` drives, so the envelope measures what
//! flies.
//!
//! # One tick at time t (control rate; a camera frame every `control_hz / camera_hz` ticks)
//! 1. Truth: the target's state at t, the vehicle's state at t.
//! 2. The autopilot's telemetry of that state (ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
//!    stamped `time_boot_ms`), and each second a HEARTBEAT in offboard; at t = 0 a
//!    heartbeat in position mode, the operator's switch to offboard, and HOME_POSITION.
//! 3. On a frame, the detector's result through the real camera at that pose, as a
//!    detection frame captured at t (one box, or none). With a detection latency
//!    (`Variant::latency_s`) the frame waits in a queue and is handed to the core at the
//!    first tick at or after `t + latency`, still stamped with its capture time t, as a
//!    detector's frames reach `run`.
//! 4. The control tick. The setpoint of steps 3–4 (a box's, or the tick's) is flown.
//! 5. The vehicle follows it for one tick of physics sub-steps.

use std::collections::VecDeque;
use std::time::Instant;

use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, ATTITUDE_QUATERNION_DATA, HEARTBEAT_DATA,
    HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA,
};
use nalgebra::Vector3;

use crate::config::ConfigError;
use crate::controller::body_rate::BodyRateConfig;
use crate::controller::{ControllerConfig, DofSet, EnvelopeConfig, Setpoint};
use crate::detection::{Candidate, Frame, TimeSource};
use crate::estimator::config::Shape;
use crate::estimator::EstimatorConfig;
use crate::flight::{Action, Actions, CoreConfig, Event, FlightCore, SetpointOut};
use crate::geometry::{Frame as EstFrame, VehicleState};
use crate::link::flavour::{px4, px4_custom_mode, Autopilot};
use crate::runtime::config::RuntimeConfig;
use crate::sim::metrics::{nees_block, nees_world, summarise, true_state, Metrics, Sample};
use crate::sim::scenario::Scenario;
use crate::sim::vehicle::Multirotor;
use crate::sim::world::{CameraPose, Detector, TargetBody};
use crate::tlog::records::FusionCode;

/// Variants of a run, on top of the scenario's own configuration.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Variant {
    /// Seed (None: the scenario's).
    pub seed: Option<u64>,
    /// Estimator frame (None: the scenario's `[estimator] frame`).
    pub frame: Option<EstFrame>,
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
    /// Detection latency (s): each frame reaches the core this long after its capture,
    /// stamped with its capture time. 0: in the tick it was captured.
    pub latency_s: f64,
}

impl Variant {
    /// A short label, e.g. `adaptive-Q level` or `constant-Q camera ×100`.
    pub fn label(&self, est: &EstimatorConfig) -> String {
        let q = if est.adaptive_q.enabled { "adaptive-Q" } else { "constant-Q" };
        let frame = match est.frame {
            EstFrame::Level => "level",
            EstFrame::Camera => "camera",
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
    /// When the filter dropped its state (s), one entry per reset or reinitialisation that
    /// `Metrics::estimator_resets` counts.
    pub reset_times_s: Vec<f64>,
}

/// Errors that stop a run before it starts.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
}

/// The simulated autopilot's boot clock reads this at t = 0 (ms; never 0, which means
/// "no time" in MAVLink).
const BOOT_MS_AT_START: u32 = 10_000;

/// The flight core of a scenario: `run`'s defaults, at the scenario's control rate, PX4,
/// velocity mode, no stream requests (the simulated autopilot streams every tick).
pub fn core_config(scenario: &Scenario, setup: &Setup) -> CoreConfig {
    let runtime = RuntimeConfig { control_rate_hz: scenario.rates.control_hz, ..RuntimeConfig::default() };
    CoreConfig {
        runtime,
        intrinsics: scenario.camera,
        mount: scenario.mount.mount(),
        estimator: setup.estimator,
        controller: setup.controller,
        envelope: setup.envelope,
        body_rate: BodyRateConfig::default(),
        autopilot: Some(Autopilot::Px4),
        telemetry_rate_hz: 0.0,
    }
}

/// What the simulated autopilot says about a vehicle state at `t_s`.
fn telemetry(t_s: f64, vs: &VehicleState) -> [MavMessage; 2] {
    let time_boot_ms = BOOT_MS_AT_START + (t_s * 1e3).round() as u32;
    let q = vs.q_nb.quaternion();
    let w = vs.w_b_radps;
    [
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms,
            q1: q.w as f32,
            q2: q.i as f32,
            q3: q.j as f32,
            q4: q.k as f32,
            rollspeed: w.x as f32,
            pitchspeed: w.y as f32,
            yawspeed: w.z as f32,
        }),
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms,
            x: vs.r_ned_m.x as f32,
            y: vs.r_ned_m.y as f32,
            z: vs.r_ned_m.z as f32,
            vx: vs.v_ned_mps.x as f32,
            vy: vs.v_ned_mps.y as f32,
            vz: vs.v_ned_mps.z as f32,
        }),
    ]
}

fn heartbeat(custom_mode: u32) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn home_position(home_ned_m: &Vector3<f64>) -> MavMessage {
    MavMessage::HOME_POSITION(HOME_POSITION_DATA {
        x: home_ned_m.x as f32,
        y: home_ned_m.y as f32,
        z: home_ned_m.z as f32,
        q: [1.0, 0.0, 0.0, 0.0],
        ..Default::default()
    })
}

/// The core's microseconds for a simulated time.
fn t_us(t_s: f64) -> u64 {
    (t_s * 1e6).round() as u64
}

/// What the core did in one tick that the metrics read.
#[derive(Default)]
struct TickView {
    setpoint: Option<SetpointOut>,
    nis: Option<(f64, usize)>,
    resets: u64,
}

impl TickView {
    fn read(&mut self, actions: &Actions) {
        for a in actions.iter() {
            match a {
                Action::Setpoint { out, .. } => self.setpoint = Some(out),
                Action::RecordEstimate { nis: Some(nis), code: FusionCode::Fused | FusionCode::RejectedNis, .. } => {
                    self.nis = Some((nis, 3));
                }
                Action::RecordReset => self.resets += 1,
                _ => {}
            }
        }
    }
}

/// Runs a scenario to its end. `progress` is called now and then with the fraction done.
pub fn run(scenario: &Scenario, variant: &Variant, progress: &mut dyn FnMut(f64)) -> Result<RunOutput, RunError> {
    let wall = Instant::now();
    let setup = Setup::new(scenario, variant)?;
    if !(variant.latency_s.is_finite() && (0.0..=5.0).contains(&variant.latency_s)) {
        return Err(ConfigError::new("latency_s", format!("must be in 0..=5 s, got {}", variant.latency_s)).into());
    }
    let latency_us = t_us(variant.latency_s);
    let mut in_flight: VecDeque<(u64, Frame)> = VecDeque::new();
    let mut reset_times_s = Vec::new();
    let mut resets_seen = 0u64;
    let mount = scenario.mount.mount();
    let k = scenario.camera;
    let mut core = FlightCore::new(core_config(scenario, &setup))?;
    if setup.reverse_angle_law {
        core = core.with_reversed_angle_law();
    }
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
    let ticks_per_heartbeat = (rates.control_hz.round() as usize).max(1);
    let substeps = rates.physics_substeps;
    let dt_phys_s = dt_s / substeps as f64;
    let n_ticks = (scenario.duration_s * rates.control_hz).round() as usize;
    let (w, h) = (k.width_px as f64, k.height_px as f64);
    let mut samples = Vec::with_capacity(n_ticks);
    let report_every = (n_ticks / 100).max(1);
    let mut resets_by_core = 0;
    let mut flown = Setpoint::HOLD;

    // The operator's handover: position mode, then offboard (an edge), and home.
    let offboard = px4_custom_mode(px4::MAIN_OFFBOARD, 0);
    for msg in [heartbeat(px4_custom_mode(px4::MAIN_POSCTL, 0)), heartbeat(offboard), home_position(&home_ned_m)] {
        core.handle(0, Event::Autopilot(&msg));
    }

    for tick in 0..n_ticks {
        let t_s = tick as f64 * dt_s;
        let now_us = t_us(t_s);
        let vs = vehicle.state();
        let target = TargetBody::new(&trajectory.state_at(t_s), &size, ground_d);
        let cam = CameraPose::of(&vs, &mount);
        let mut view = TickView::default();
        for msg in telemetry(t_s, &vs) {
            view.read(&core.handle(now_us, Event::Autopilot(&msg)));
        }
        if tick % ticks_per_heartbeat == 0 {
            view.read(&core.handle(now_us, Event::Autopilot(&heartbeat(offboard))));
        }
        let is_frame = tick % ticks_per_frame == 0;
        let detection = is_frame.then(|| detector.detect(t_s, &target, &cam));
        let bbox = detection.and_then(|d| d.bbox);
        if let Some(d) = &detection {
            let deliver_us = now_us + latency_us;
            let frame = Frame {
                t_capture_unix_s: now_us as f64 * 1e-6,
                t_receipt_unix_s: deliver_us as f64 * 1e-6,
                time_source: TimeSource::Capture,
                boxes: d.bbox.iter().map(|b| Candidate { bbox: *b, score: 1.0, class: None, id: None }).collect(),
            };
            in_flight.push_back((deliver_us, frame));
        }
        while in_flight.front().is_some_and(|(due, _)| *due <= now_us) {
            let (_, frame) = in_flight.pop_front().expect("front exists");
            view.read(&core.handle(now_us, Event::Detections(&frame)));
        }
        view.read(&core.handle(now_us, Event::Tick));
        resets_by_core += view.resets;
        let c = core.target().estimator().counters();
        let resets_now = c.resets_gap + c.resets_coast + c.resets_numerical + c.reinit_rejected + c.resets_diverged + resets_by_core;
        for _ in resets_seen..resets_now {
            reset_times_s.push(t_s);
        }
        resets_seen = resets_now;
        if let Some(SetpointOut::Velocity(sp)) = view.setpoint {
            flown = sp;
        }
        let est = core.target().estimate_now();
        let psi_rad = est.as_ref().and_then(|e| core.controller().command(e, &vs).psi_rad);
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
            nis: view.nis,
            setpoint: flown,
            psi_rad,
            d_des_m,
            q_vel: est.map(|e| e.q_diag[crate::estimator::idx::VEL]),
            edge_noise_px: core.target().estimator().edge_noise_px(),
            size_scale: core.target().estimator().size_scale(),
            p_manoeuvre: core.target().estimator().model_probabilities().map(|mu| mu[crate::estimator::imm::MANOEUVRE]),
            truth_heading_rad: target.heading_rad,
            est_heading_rad: core.target().estimator().heading_rad(),
        });
        step_vehicle(&mut vehicle, &flown, substeps, dt_phys_s);
        if tick % report_every == 0 {
            progress(tick as f64 / n_ticks as f64);
        }
    }
    progress(1.0);

    let occlusions = detector.occlusions().to_vec();
    let mut metrics = summarise(&samples, scenario.metrics.settle_s, &occlusions);
    let c = core.target().estimator().counters();
    metrics.estimator_resets = c.resets_gap + c.resets_coast + c.resets_numerical + c.reinit_rejected + c.resets_diverged + resets_by_core;
    metrics.scenario = scenario.name.clone();
    metrics.seed = setup.seed;
    metrics.wall_s = wall.elapsed().as_secs_f64();
    Ok(RunOutput { setup, samples, metrics, occlusions, reset_times_s })
}

fn step_vehicle(vehicle: &mut Multirotor, sp: &Setpoint, substeps: u32, dt_s: f64) {
    for _ in 0..substeps {
        vehicle.step(sp, dt_s);
    }
}
