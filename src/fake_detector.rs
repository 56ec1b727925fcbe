//! The logic of `boxtrack fake-detector`: a scenario's target placed next to a vehicle flown by
//! a real autopilot (or the mock), seen through the scenario's camera and detector model, as
//! the datagrams a detector would send to `boxtrack run`.
//!
//! Owns: where the scenario's world lands in the autopilot's local frame (`Placement`), when
//! the scenario starts (`StartRule`), one camera frame from a vehicle pose (`FakeDetector`),
//! the datagram text and the ground-truth records. Must never: do I/O or read a clock (every
//! time is an argument; `commands::fake_detector` owns the sockets and files), or model the
//! camera and detector itself — the target box, its projection and the detector's noise,
//! dropouts, occlusions and clipping are `sim::world`'s, exactly as `boxtrack sim` uses them.
//!
//! # Placement (decided here, documented in docs/sitl.md)
//! - `relative` (default): the scenario's world is moved rigidly (a turn about the vertical
//!   and a horizontal shift) so that the scenario's vehicle start (north, east, yaw) lands on
//!   the vehicle's actual pose when the scenario starts. The target's start relative to the
//!   vehicle is then the scenario's, wherever the autopilot took off and whichever way it
//!   faces. Heights are not moved: the target stands on `D = target.ground_d_m` of the
//!   autopilot's local frame, whose origin PX4, ArduPilot and the mock put on the ground at
//!   home.
//! - `absolute`: scenario coordinates are the autopilot's local NED as they are.
//!
//! # Time
//! Scenario time `τ = t − t0`, `t` the capture time (companion UNIX s: the time of the pose
//! the frame is made from) and `t0` the capture time of the first frame after the start rule
//! held. Occlusions and the trajectory run on `τ`.

use nalgebra::{Rotation2, Vector2};
use serde::Serialize;

use crate::camera::{BoxPx, Intrinsics};
use crate::geometry::{wrap_pi, CameraMount, VehicleState};
use crate::sim::closed_loop::{Setup, Variant};
use crate::sim::scenario::Scenario;
use crate::sim::trajectory::{TargetState, Trajectory};
use crate::sim::world::{BoxSize, CameraPose, Detection, Detector, Outcome, TargetBody};

/// How the scenario's world is placed in the autopilot's local frame (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PlacementMode {
    #[default]
    Relative,
    Absolute,
}

/// A rigid horizontal move of the scenario's world: `r ↦ R (r − from) + to`, heading + yaw.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Placement {
    /// The scenario point that is moved onto `to_ne_m` (north, east; m).
    pub from_ne_m: [f64; 2],
    pub to_ne_m: [f64; 2],
    /// Turn about the vertical (rad, north towards east).
    pub yaw_rad: f64,
}

impl Placement {
    /// Scenario coordinates as they are.
    pub fn absolute() -> Self {
        Self { from_ne_m: [0.0, 0.0], to_ne_m: [0.0, 0.0], yaw_rad: 0.0 }
    }

    /// Moves the scenario's vehicle start (`scenario_ne_m`, `scenario_yaw_rad`) onto the
    /// vehicle's actual pose.
    pub fn relative(scenario_ne_m: [f64; 2], scenario_yaw_rad: f64, actual_ne_m: [f64; 2], actual_yaw_rad: f64) -> Self {
        Self { from_ne_m: scenario_ne_m, to_ne_m: actual_ne_m, yaw_rad: wrap_pi(actual_yaw_rad - scenario_yaw_rad) }
    }

    /// The placement of `mode` for a scenario whose vehicle actually starts at `actual`.
    pub fn of(mode: PlacementMode, scenario: &Scenario, actual: &VehicleState) -> Self {
        match mode {
            PlacementMode::Absolute => Self::absolute(),
            PlacementMode::Relative => {
                let p = scenario.vehicle.position_ned_m;
                Self::relative(
                    [p[0], p[1]],
                    scenario.vehicle.yaw_deg.to_radians(),
                    [actual.r_ned_m.x, actual.r_ned_m.y],
                    actual.yaw_rad(),
                )
            }
        }
    }

    fn rotation(&self) -> Rotation2<f64> {
        Rotation2::new(self.yaw_rad)
    }

    /// A scenario point (north, east) in the autopilot's frame.
    pub fn point(&self, r_ne_m: &Vector2<f64>) -> Vector2<f64> {
        self.rotation() * (r_ne_m - Vector2::from(self.from_ne_m)) + Vector2::from(self.to_ne_m)
    }

    /// A scenario target state in the autopilot's frame.
    pub fn apply(&self, s: &TargetState) -> TargetState {
        TargetState {
            r_ne_m: self.point(&s.r_ne_m),
            v_ne_mps: self.rotation() * s.v_ne_mps,
            heading_rad: wrap_pi(s.heading_rad + self.yaw_rad),
        }
    }
}

/// When the scenario starts: the vehicle armed (if required) and at least `min_alt_m` above
/// the target's ground.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StartRule {
    pub min_alt_m: f64,
    pub require_armed: bool,
}

impl StartRule {
    /// The default for a scenario: armed, and 80% of the scenario's start height above the
    /// target's ground (a take-off to the scenario's height passes it on the way up).
    pub fn for_scenario(scenario: &Scenario) -> Self {
        Self { min_alt_m: 0.8 * start_height_m(scenario), require_armed: true }
    }

    pub fn holds(&self, scenario: &Scenario, armed: bool, vehicle: &VehicleState) -> bool {
        let alt = scenario.target.ground_d_m - vehicle.r_ned_m.z;
        (armed || !self.require_armed) && alt >= self.min_alt_m
    }
}

/// The scenario vehicle's start height above the target's ground (m).
pub fn start_height_m(scenario: &Scenario) -> f64 {
    scenario.target.ground_d_m - scenario.vehicle.position_ned_m[2]
}

/// One camera frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameOut {
    /// Capture time (companion UNIX s) = the time of the pose it was made from.
    pub t_unix_s: f64,
    /// Scenario time (s).
    pub t_scenario_s: f64,
    /// The target in the autopilot's frame.
    pub target: TargetBody,
    pub camera: CameraPose,
    pub detection: Detection,
}

/// The scenario's target, camera and detector, running on the autopilot's clock.
#[derive(Debug, Clone)]
pub struct FakeDetector {
    trajectory: Trajectory,
    size: BoxSize,
    ground_d_m: f64,
    mount: CameraMount,
    detector: Detector,
    placement: Placement,
    t0_unix_s: f64,
    duration_s: f64,
}

impl FakeDetector {
    /// Starts `scenario` (validated) at `t0_unix_s`, for `duration_s`, on `seed`.
    pub fn new(scenario: &Scenario, seed: u64, duration_s: f64, placement: Placement, t0_unix_s: f64) -> Self {
        Self {
            trajectory: scenario.trajectory(),
            size: scenario.target.size(),
            ground_d_m: scenario.target.ground_d_m,
            mount: scenario.mount.mount(),
            detector: Detector::new(scenario.detector.clone(), scenario.camera, seed, duration_s),
            placement,
            t0_unix_s,
            duration_s,
        }
    }

    pub fn placement(&self) -> &Placement {
        &self.placement
    }

    pub fn t0_unix_s(&self) -> f64 {
        self.t0_unix_s
    }

    /// Whether the scenario is over at `t_unix_s`.
    pub fn finished(&self, t_unix_s: f64) -> bool {
        t_unix_s - self.t0_unix_s >= self.duration_s
    }

    /// The target in the autopilot's frame at scenario time `t_scenario_s`.
    pub fn target_at(&self, t_scenario_s: f64) -> TargetBody {
        let s = self.placement.apply(&self.trajectory.state_at(t_scenario_s.max(0.0)));
        TargetBody::new(&s, &self.size, self.ground_d_m)
    }

    /// The frame captured at `t_unix_s` by the camera of a vehicle in `vehicle` (its pose at
    /// that time): the same detector step `boxtrack sim` takes.
    pub fn frame(&mut self, t_unix_s: f64, vehicle: &VehicleState) -> FrameOut {
        let t_scenario_s = t_unix_s - self.t0_unix_s;
        let target = self.target_at(t_scenario_s);
        let camera = CameraPose::of(vehicle, &self.mount);
        let detection = self.detector.detect(t_scenario_s, &target, &camera);
        FrameOut { t_unix_s, t_scenario_s, target, camera, detection }
    }
}

/// The datagram of `boxtrack run`'s UDP source (detection module doc) for one frame: the
/// box if there is one, an empty list otherwise ("frame seen, no target").
pub fn datagram(t_unix_s: f64, k: &Intrinsics, bbox: Option<&BoxPx>) -> String {
    let detections: Vec<serde_json::Value> = bbox
        .map(|b| serde_json::json!({"x0": b.x0, "y0": b.y0, "x1": b.x1, "y1": b.y1, "score": 1.0, "class": "car", "id": 1}))
        .into_iter()
        .collect();
    serde_json::json!({"t": t_unix_s, "w": k.width_px, "h": k.height_px, "detections": detections}).to_string()
}

/// The ground-truth CSV's header (one row per camera frame; `docs/sitl.md`).
pub const TRUTH_HEADER: &str = "t_unix_s,t_s,n_m,e_m,d_m,vn_mps,ve_mps,vd_mps,heading_rad,outcome,\
cam_n_m,cam_e_m,cam_d_m,true_x0,true_y0,true_x1,true_y1";

/// One ground-truth row: the target's centre and velocity (NED), heading, the detector's
/// outcome, the camera position used and the noise-free box (empty if not in front).
pub fn truth_row(f: &FrameOut) -> String {
    let c = &f.target.centre_ned_m;
    let v = &f.target.v_ned_mps;
    let r = &f.camera.r_c_ned_m;
    let b = f
        .detection
        .true_box
        .map_or_else(|| ",,,".to_owned(), |b| format!("{:.3},{:.3},{:.3},{:.3}", b.x0, b.y0, b.x1, b.y1));
    format!(
        "{:.6},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{},{:.4},{:.4},{:.4},{}",
        f.t_unix_s,
        f.t_scenario_s,
        c.x,
        c.y,
        c.z,
        v.x,
        v.y,
        v.z,
        f.target.heading_rad,
        f.detection.outcome.as_str(),
        r.x,
        r.y,
        r.z,
        b
    )
}

/// What the metrics need to know about the run, beside the truth rows (`<truth>.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Meta {
    pub scenario: String,
    pub seed: u64,
    pub duration_s: f64,
    pub camera_hz: f64,
    pub t0_unix_s: f64,
    pub placement_mode: PlacementMode,
    pub placement: Placement,
    pub start_rule: StartRule,
    /// Frames before this scenario time are left out of the metrics (`[metrics] settle_s`).
    pub settle_s: f64,
    /// The horizontal camera–target-centre distance the controller aims for (as `sim`).
    pub d_des_m: f64,
    pub width_px: u32,
    pub height_px: u32,
    pub lever_b_m: [f64; 3],
}

impl Meta {
    pub fn new(scenario: &Scenario, seed: u64, duration_s: f64, mode: PlacementMode, det: &FakeDetector, rule: StartRule) -> Self {
        let setup = Setup::new(scenario, &Variant::default()).expect("validated scenario");
        Self {
            scenario: scenario.name.clone(),
            seed,
            duration_s,
            camera_hz: scenario.rates.camera_hz,
            t0_unix_s: det.t0_unix_s,
            placement_mode: mode,
            placement: det.placement,
            start_rule: rule,
            settle_s: scenario.metrics.settle_s,
            d_des_m: setup.desired_distance_m(),
            width_px: scenario.camera.width_px,
            height_px: scenario.camera.height_px,
            lever_b_m: scenario.mount.lever_b_m,
        }
    }
}

/// Running counts of the frames sent, by outcome.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Counts {
    pub frames: u64,
    pub detected: u64,
    pub behind: u64,
    pub out_of_view: u64,
    pub occluded: u64,
    pub dropout: u64,
    /// In view, but the noisy box fell under the detector's minimum size (`Outcome::Missed`).
    pub missed: u64,
    /// Camera ticks with no pose at the capture time (no frame made).
    pub no_pose: u64,
}

impl Counts {
    pub fn add(&mut self, o: Outcome) {
        self.frames += 1;
        match o {
            Outcome::Detected => self.detected += 1,
            Outcome::Behind => self.behind += 1,
            Outcome::OutOfView => self.out_of_view += 1,
            Outcome::Occluded => self.occluded += 1,
            Outcome::Dropout => self.dropout += 1,
            Outcome::Missed => self.missed += 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detection::{DetectionConfig, Validator};
    use crate::sim::closed_loop;
    use nalgebra::{UnitQuaternion, Vector3};
    use std::f64::consts::{FRAC_PI_2, PI};

    fn vehicle(n: f64, e: f64, d: f64, yaw: f64) -> VehicleState {
        VehicleState {
            r_ned_m: Vector3::new(n, e, d),
            v_ned_mps: Vector3::zeros(),
            q_nb: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            w_b_radps: Vector3::zeros(),
        }
    }

    fn paper() -> Scenario {
        Scenario::load("paper").unwrap().0
    }

    #[test]
    fn relative_placement_keeps_the_target_where_the_scenario_has_it_seen_from_the_vehicle() {
        let s = paper();
        let p0 = s.vehicle.position_ned_m;
        let scn_vehicle = vehicle(p0[0], p0[1], p0[2], s.vehicle.yaw_deg.to_radians());
        // The real vehicle took off elsewhere, facing east.
        let actual = vehicle(12.0, -7.0, -1.0, FRAC_PI_2);
        let pl = Placement::of(PlacementMode::Relative, &s, &actual);
        let target0 = TargetBody::new(&s.trajectory().state_at(0.0), &s.target.size(), s.target.ground_d_m);
        let placed = TargetBody::new(&pl.apply(&s.trajectory().state_at(0.0)), &s.target.size(), s.target.ground_d_m);
        // The target in the camera: identical in both worlds.
        let m = s.mount.mount();
        let a = CameraPose::of(&scn_vehicle, &m).to_camera(&target0.centre_ned_m);
        let b = CameraPose::of(&actual, &m).to_camera(&placed.centre_ned_m);
        assert!((a - b).norm() < 1e-9, "{a} vs {b}");
        // The vehicle's start maps onto the actual pose, headings turn with it.
        let v = pl.point(&Vector2::new(p0[0], p0[1]));
        assert!((v - Vector2::new(12.0, -7.0)).norm() < 1e-12);
        let h0 = s.trajectory().state_at(0.0).heading_rad;
        assert!((wrap_pi(placed.heading_rad - h0) - wrap_pi(FRAC_PI_2 - PI)).abs() < 1e-12);
    }

    #[test]
    fn absolute_placement_is_the_identity() {
        let s = paper();
        let pl = Placement::of(PlacementMode::Absolute, &s, &vehicle(3.0, 4.0, -2.0, 1.0));
        let st = s.trajectory().state_at(17.0);
        assert_eq!(pl.apply(&st).r_ne_m, st.r_ne_m);
        assert_eq!(pl.apply(&st).v_ne_mps, st.v_ne_mps);
    }

    /// The fake detector's frames are the simulator's: same target, same camera, same noise
    /// for the same seed and pose — the first frames of `boxtrack sim` on `paper` reproduced.
    #[test]
    fn frames_are_the_simulators_frames() {
        let s = paper();
        let run = closed_loop::run(&Scenario { duration_s: 1.0, ..s.clone() }, &Variant::default(), &mut |_| {}).unwrap();
        let t0 = 1_765_584_000.0;
        let mut fd = FakeDetector::new(&s, s.seed, 1.0, Placement::absolute(), t0);
        let mut compared = 0;
        for sample in run.samples.iter().filter(|x| x.is_frame) {
            let f = fd.frame(t0 + sample.t_s, &sample.vehicle);
            assert_eq!(Some(f.detection.outcome), sample.outcome, "t {}", sample.t_s);
            assert_eq!(f.detection.bbox, sample.bbox, "t {}", sample.t_s);
            assert!((f.target.centre_ned_m - sample.truth_centre_ned_m).norm() < 1e-9);
            compared += 1;
        }
        assert!(compared >= 40, "{compared}");
    }

    #[test]
    fn the_start_rule_waits_for_armed_and_height() {
        let s = paper();
        let rule = StartRule::for_scenario(&s);
        assert!((rule.min_alt_m - 0.8).abs() < 1e-12);
        assert!(!rule.holds(&s, true, &vehicle(0.0, 0.0, -0.5, 0.0)));
        assert!(!rule.holds(&s, false, &vehicle(0.0, 0.0, -1.0, 0.0)));
        assert!(rule.holds(&s, true, &vehicle(0.0, 0.0, -0.9, 0.0)));
    }

    #[test]
    fn the_scenario_ends_after_its_duration() {
        let s = paper();
        let fd = FakeDetector::new(&s, 1, 10.0, Placement::absolute(), 100.0);
        assert!(!fd.finished(109.9));
        assert!(fd.finished(110.0));
    }

    /// What is sent is what `boxtrack run` accepts: its own validator parses the datagram
    /// back to the same box and capture time.
    #[test]
    fn datagrams_pass_the_runtimes_validator() {
        let k = Intrinsics::default();
        let b = BoxPx { x0: 100.25, y0: 120.5, x1: 420.0, y1: 230.75 };
        let t = 1_765_584_000.123456;
        let mut v = Validator::new(DetectionConfig::default(), &k);
        let f = v.datagram(datagram(t, &k, Some(&b)).as_bytes(), t + 0.05).unwrap();
        assert_eq!(f.t_capture_unix_s, t);
        assert_eq!(f.boxes.len(), 1);
        assert_eq!(f.boxes[0].bbox, b);
        let f = v.datagram(datagram(t + 0.02, &k, None).as_bytes(), t + 0.07).unwrap();
        assert!(f.boxes.is_empty());
    }

    #[test]
    fn truth_rows_match_the_header() {
        let s = paper();
        let mut fd = FakeDetector::new(&s, 1, 10.0, Placement::absolute(), 100.0);
        let p = s.vehicle.position_ned_m;
        let f = fd.frame(100.5, &vehicle(p[0], p[1], p[2], PI));
        let row = truth_row(&f);
        assert_eq!(row.split(',').count(), TRUTH_HEADER.split(',').count(), "{row}");
        assert!(row.starts_with("100.500000,0.5000,"), "{row}");
    }
}
