//! The flight core: everything between an input and a setpoint, sans-IO.
//!
//! Owns: the supervisor (link, phase, engagement), the vehicle's pose history and the age of
//! every input, the target (`target::TargetTrack`: box cap, gate, selector, estimator and
//! shadow), the controller, the envelope, the body-rate loop, home, the telemetry-rate check,
//! and the notices that tell the GCS why boxtrack is holding. Driven by
//! `FlightCore::handle(t_us, Event) -> Actions` on ONE monotonic clock. Must never: read a
//! clock, open a socket or a file, encode a frame, or emit a non-finite setpoint. `run`
//! (`runtime::live`), `sim` (`sim::closed_loop`) and `replay` drive it, so what the
//! simulator and the envelope measure is what flies.
//!
//! # The clock
//! `t_us` is microseconds on the driver's monotonic clock, offset so that it reads as UNIX
//! time at the driver's start (so the tlog, which stores UNIX µs, stores it unchanged and a
//! replay feeds the same numbers back bit for bit). Every time inside is that clock: the
//! autopilot's `time_boot_ms` and the detector's capture times are mapped onto it by the
//! driver before they arrive here (`link::vehicle::BootClock`, `detection::Validator`).
//!
//! # Ages (`RuntimeConfig`; docs/run.md)
//! - Pose: the newest attitude and position samples must be at most `pose_max_age_s` old,
//!   or there is no pose: no tracking setpoint; velocity mode holds (zero velocity, slewed,
//!   no boundary logic on a stale pose), body-rate mode levels (zero roll and pitch at the
//!   last known yaw, with the flavour's altitude-holding thrust). A notice says so.
//! - Link: no heartbeat for `link_timeout_s` (supervisor), or `Event::LinkDown`.
//! - Detections: their age at receipt is judged by the validator (`max_age_s`); here a
//!   capture time ahead of the clock is clamped, one before the filter's last step dropped.
//! - Telemetry rate: measured over `telemetry_check_s`; below `telemetry_min_fraction` of
//!   the rate asked for, the streams are requested again (also after identification, after
//!   a link loss, and after an autopilot reboot).
//!
//! # Who hands over control
//! Only the operator: at start, as after a link loss, a vehicle already in offboard/GUIDED
//! is not engaged until it leaves that mode and comes back (supervisor). Home for the
//! envelope is HOME_POSITION (the takeoff point); without it boxtrack tracks nothing and the
//! hold never uses a boundary. No hold ever commands a climb (`Envelope::hold`).
//!
//! # Budget
//! At most `max_boxes_per_frame` candidates per frame, one prediction for all of them.

pub mod target;

use mavlink::dialects::ardupilotmega::{MavMessage, MavModeFlag};
use nalgebra::{UnitQuaternion, Vector3};

use crate::camera::Intrinsics;
use crate::config::ConfigError;
use crate::controller::body_rate::{BodyRateConfig, BodyRateLoop, ThrustSemantics};
use crate::controller::ibvs::IbvsFault;
use crate::controller::keep_out::VehicleLimits;
use crate::controller::{ControllerConfig, Envelope, EnvelopeConfig, Ibvs, Setpoint};
use crate::detection::Frame;
use crate::estimator::{Estimate, EstimatorConfig, TargetEstimator};
use crate::geometry::{CameraMount, VehicleState};
use crate::link::flavour::{Autopilot, ModeRequest, Unsupported, Vehicle};
use crate::link::vehicle::{VehicleConfig, VehicleTracker};
use crate::runtime::config::{CommandMode, RunConfig, RuntimeConfig};
use crate::small_list::SmallList;
use crate::runtime::supervisor::{self, Command, Engagement, ModeGoal, Phase, Status, Supervisor, VehicleMode};
use crate::tlog::records::FusionCode;

pub use target::{FrameOutcome, TargetCounters, TargetTrack};

/// What the core needs to fly: the run configuration's flight-relevant sections.
#[derive(Debug, Clone, PartialEq)]
pub struct CoreConfig {
    pub runtime: RuntimeConfig,
    pub intrinsics: Intrinsics,
    pub mount: CameraMount,
    pub estimator: EstimatorConfig,
    pub controller: ControllerConfig,
    pub envelope: EnvelopeConfig,
    pub body_rate: BodyRateConfig,
    /// The flavour from the configuration (`None`: from the heartbeat).
    pub autopilot: Option<Autopilot>,
    /// Telemetry rate asked of the autopilot (Hz; 0 = ask for nothing, check nothing).
    pub telemetry_rate_hz: f64,
}

impl CoreConfig {
    pub fn from_run(cfg: &RunConfig) -> Self {
        Self {
            runtime: cfg.runtime,
            intrinsics: cfg.camera.intrinsics,
            mount: cfg.camera.mount.mount(),
            estimator: cfg.estimator,
            controller: cfg.controller,
            envelope: cfg.envelope,
            body_rate: cfg.body_rate,
            autopilot: cfg.autopilot.forced(),
            telemetry_rate_hz: cfg.link.telemetry_rate_hz,
        }
    }
}

/// What happened, stamped by the driver with the core's clock.
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// A message from the configured autopilot (the inbound filter has judged the sender).
    Autopilot(&'a MavMessage),
    /// One camera frame's detections, times already on the core's clock.
    Detections(&'a Frame),
    /// The control tick (the driver runs it at `control_rate_hz`, on time).
    Tick,
    /// The transport itself failed (a serial hangup): link loss at once.
    LinkDown,
    /// SIGINT / SIGTERM.
    Shutdown,
}

/// A setpoint as it leaves the core (the driver encodes it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SetpointOut {
    /// SET_POSITION_TARGET_LOCAL_NED, velocity + yaw rate.
    Velocity(Setpoint),
    /// SET_ATTITUDE_TARGET, body rates + thrust.
    BodyRate { w_b_radps: Vector3<f64>, thrust: f64 },
    /// SET_ATTITUDE_TARGET, attitude only: level (zero roll and pitch) at `yaw_rad`, with
    /// the altitude-holding thrust of the flavour. Used when the pose is stale.
    Level { yaw_rad: f64, thrust: f64 },
}

impl SetpointOut {
    pub fn is_finite(&self) -> bool {
        match self {
            SetpointOut::Velocity(sp) => sp.is_finite(),
            SetpointOut::BodyRate { w_b_radps, thrust } => w_b_radps.iter().all(|v| v.is_finite()) && thrust.is_finite(),
            SetpointOut::Level { yaw_rad, thrust } => yaw_rad.is_finite() && thrust.is_finite(),
        }
    }
}

/// Why a tracking setpoint became a hold (said to the GCS when it changes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// No pose, or the newest is older than `pose_max_age_s`.
    PoseStale,
    /// No HOME_POSITION yet.
    NoHome,
    /// No estimate to act on.
    NoEstimate,
    /// The shadow estimate could not be advanced to now.
    EstimatorFault,
    Controller(IbvsFault),
}

/// Things the GCS should hear that are not the supervisor's states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Notice {
    Holding(HoldReason),
    /// Tracking setpoints flow again.
    Resumed,
    /// The measured telemetry rate was below what was asked: asked again.
    TelemetryLow { measured_hz: f64 },
    /// The autopilot or vehicle type cannot be commanded (refused at identification).
    Unsupported(Unsupported),
}

impl std::fmt::Display for Notice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Notice::Holding(HoldReason::PoseStale) => write!(f, "boxtrack: pose stale, holding"),
            Notice::Holding(HoldReason::NoHome) => write!(f, "boxtrack: no home position, holding"),
            Notice::Holding(HoldReason::NoEstimate) => write!(f, "boxtrack: no estimate, holding"),
            Notice::Holding(HoldReason::EstimatorFault) => write!(f, "boxtrack: estimator fault, holding"),
            Notice::Holding(HoldReason::Controller(e)) => write!(f, "boxtrack: controller {e:?}, holding"),
            Notice::Resumed => write!(f, "boxtrack: tracking setpoints resumed"),
            Notice::TelemetryLow { measured_hz } => write!(f, "boxtrack: telemetry {measured_hz:.0} Hz, re-asking"),
            Notice::Unsupported(why) => write!(f, "boxtrack: {why}"),
        }
    }
}

impl Notice {
    pub fn is_warning(&self) -> bool {
        !matches!(self, Notice::Resumed)
    }
}

/// What the driver must do, in order. (`RecordEstimate` carries the estimate by value, so
/// the list needs no heap; the size difference between variants is the price.)
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Send this setpoint. `box_triggered`: a box caused it (for the latency).
    Setpoint { out: SetpointOut, cmd: Command, box_triggered: bool },
    RequestMode(ModeGoal),
    /// Ask for the telemetry streams at `telemetry_rate_hz`.
    RequestStreams,
    /// Ask for HOME_POSITION.
    RequestHome,
    Status(Status),
    Notice(Notice),
    /// Record the frame just handled; `offered` indexes its boxes.
    RecordDetection { offered: Option<usize> },
    /// Record one estimator step.
    RecordEstimate { t_us: u64, est: Estimate, nis: Option<f64>, code: FusionCode },
    /// Record that the filter was dropped (a replay resets there).
    RecordReset,
}

/// The actions of one event, inline: no heap per event.
pub type Actions = SmallList<Action, 24>;

impl Actions {
    /// The last setpoint among the actions, if any.
    pub fn setpoint(&self) -> Option<SetpointOut> {
        self.iter().filter_map(|a| if let Action::Setpoint { out, .. } = a { Some(out) } else { None }).last()
    }
}

/// The core's counters (the driver adds its own I/O counters).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CoreCounters {
    /// Tracking setpoints replaced by the hold (any `HoldReason`).
    pub track_fell_back_to_hold: u64,
    /// Setpoints that came out non-finite and were replaced by the hold (should stay 0).
    pub non_finite_setpoints: u64,
    /// Setpoints sent while the pose was stale (holds / levels).
    pub stale_pose_setpoints: u64,
    pub controller_faults: u64,
    pub stream_requests: u64,
    pub home_requests: u64,
    /// Frames with boxes but no pose at their capture time.
    pub detection_no_pose: u64,
    pub estimates_recorded: u64,
}

/// Telemetry-rate check: samples counted over a window, compared with the rate asked.
#[derive(Debug, Clone, Copy, Default)]
struct RateCheck {
    window_start_s: Option<f64>,
    samples_at_start: u64,
    requested_at_s: Option<f64>,
}

/// The flight core.
#[derive(Debug, Clone)]
pub struct FlightCore {
    cfg: CoreConfig,
    sup: Supervisor,
    vehicle: VehicleTracker,
    target: TargetTrack,
    ibvs: Ibvs,
    envelope: Envelope,
    body_rate: Option<BodyRateLoop>,
    autopilot: Option<Autopilot>,
    home_ned_m: Option<Vector3<f64>>,
    home_requested_s: Option<f64>,
    last_command_s: Option<f64>,
    holding: Option<HoldReason>,
    rate: RateCheck,
    clock_resets_seen: u64,
    unsupported_said: bool,
    counters: CoreCounters,
}

impl FlightCore {
    /// A home request is repeated this often until HOME_POSITION arrives (s).
    const HOME_RETRY_S: f64 = 5.0;

    pub fn new(cfg: CoreConfig) -> Result<Self, ConfigError> {
        let estimator = TargetEstimator::new(cfg.estimator, cfg.intrinsics, cfg.mount)?;
        let mut core = Self {
            sup: Supervisor::new(cfg.runtime),
            vehicle: VehicleTracker::new(VehicleConfig::default()).with_autopilot_override(cfg.autopilot),
            target: TargetTrack::new(estimator, cfg.runtime.max_boxes_per_frame),
            ibvs: Ibvs::new(cfg.controller, VehicleLimits::from_envelope(&cfg.envelope))?,
            envelope: Envelope::new(cfg.envelope)?,
            body_rate: None,
            autopilot: None,
            home_ned_m: None,
            home_requested_s: None,
            last_command_s: None,
            holding: None,
            rate: RateCheck::default(),
            clock_resets_seen: 0,
            unsupported_said: false,
            counters: CoreCounters::default(),
            cfg,
        };
        if let Some(a) = core.cfg.autopilot {
            core.set_autopilot(a)?;
        }
        Ok(core)
    }

    /// The same core with the viewing-angle law reversed (the sim's proof that its sign
    /// matters; never reachable from a configuration).
    #[doc(hidden)]
    pub fn with_reversed_angle_law(mut self) -> Self {
        self.ibvs = self.ibvs.with_reversed_angle_law();
        self
    }

    pub fn config(&self) -> &CoreConfig {
        &self.cfg
    }

    pub fn phase(&self) -> Phase {
        self.sup.phase()
    }

    pub fn engagement(&self) -> Engagement {
        self.sup.engagement()
    }

    pub fn autopilot(&self) -> Option<Autopilot> {
        self.autopilot
    }

    pub fn vehicle(&self) -> &VehicleTracker {
        &self.vehicle
    }

    pub fn target(&self) -> &TargetTrack {
        &self.target
    }

    pub fn controller(&self) -> &Ibvs {
        &self.ibvs
    }

    pub fn counters(&self) -> CoreCounters {
        self.counters
    }

    pub fn home_ned_m(&self) -> Option<Vector3<f64>> {
        self.home_ned_m
    }

    /// Why tracking setpoints are being held, if they are.
    pub fn holding(&self) -> Option<HoldReason> {
        self.holding
    }

    pub fn handle(&mut self, t_us: u64, event: Event<'_>) -> Actions {
        let now = t_us as f64 * 1e-6;
        let mut out = Actions::default();
        match event {
            Event::Autopilot(msg) => self.on_autopilot(now, msg, &mut out),
            Event::Detections(frame) => self.on_frame(now, frame, &mut out),
            Event::Tick => {
                let sup = self.sup.handle(now, supervisor::Event::Tick);
                self.perform(now, &sup, false, &mut out);
                self.check_telemetry(now, &mut out);
                self.check_home(now, &mut out);
            }
            Event::LinkDown => {
                let sup = self.sup.handle(now, supervisor::Event::LinkDown);
                self.perform(now, &sup, false, &mut out);
            }
            Event::Shutdown => {
                let sup = self.sup.handle(now, supervisor::Event::Shutdown);
                self.perform(now, &sup, false, &mut out);
            }
        }
        out
    }

    // ---- inputs -------------------------------------------------------------------------

    fn on_autopilot(&mut self, now: f64, msg: &MavMessage, out: &mut Actions) {
        self.vehicle.handle(now, msg);
        if self.vehicle.counters().clock_resets > self.clock_resets_seen {
            // The autopilot rebooted (or its clock jumped): its stream settings are gone.
            self.clock_resets_seen = self.vehicle.counters().clock_resets;
            self.request_streams(now, out);
        }
        match msg {
            MavMessage::HEARTBEAT(h) => self.on_heartbeat(now, h.custom_mode, h.base_mode, out),
            MavMessage::HOME_POSITION(h) => {
                let r = Vector3::new(h.x as f64, h.y as f64, h.z as f64);
                if r.iter().all(|v| v.is_finite()) {
                    self.home_ned_m = Some(r);
                    // Home is on the ground: the target stands at its height (flat ground).
                    self.target.set_ground_d(Some(r.z));
                }
            }
            _ => {}
        }
    }

    fn on_heartbeat(&mut self, now: f64, custom_mode: u32, base_mode: MavModeFlag, out: &mut Actions) {
        let Some(identified) = self.vehicle.heartbeat().map(|h| h.identify()) else { return };
        let vehicle = match identified {
            Ok(v) => v,
            Err(why) => {
                // Refused at identification: the supervisor never hears of this vehicle, so
                // nothing is ever streamed to it.
                self.say_unsupported(why, out);
                return;
            }
        };
        let autopilot = vehicle.autopilot;
        if self.autopilot != Some(autopilot) && self.set_autopilot(autopilot).is_err() {
            return;
        }
        let was_waiting = self.sup.phase() == Phase::WaitingForLink;
        let armed = base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        let sup = self.sup.handle(now, supervisor::Event::Heartbeat { mode: vehicle_mode(vehicle, custom_mode), armed });
        if was_waiting && self.sup.phase() != Phase::WaitingForLink {
            // Identified, or back after a link loss: ask for what the core needs.
            self.request_streams(now, out);
            if self.home_ned_m.is_none() {
                self.request_home(now, out);
            }
        }
        self.perform(now, &sup, false, out);
    }

    fn say_unsupported(&mut self, why: Unsupported, out: &mut Actions) {
        if !self.unsupported_said {
            self.unsupported_said = true;
            out.push(Action::Notice(Notice::Unsupported(why)));
        }
    }

    /// The flavour is known: it fixes the mode encoding and the body-rate thrust semantics.
    fn set_autopilot(&mut self, autopilot: Autopilot) -> Result<(), ConfigError> {
        self.autopilot = Some(autopilot);
        self.body_rate = Some(BodyRateLoop::new(self.cfg.body_rate, self.thrust_semantics())?);
        Ok(())
    }

    fn thrust_semantics(&self) -> ThrustSemantics {
        self.cfg.body_rate.thrust.unwrap_or(match self.autopilot {
            Some(Autopilot::ArduPilot) => ThrustSemantics::ClimbRate,
            _ => ThrustSemantics::Normalised,
        })
    }

    fn on_frame(&mut self, now: f64, frame: &Frame, out: &mut Actions) {
        let t = match self.target.step_time(frame.t_capture_unix_s, now) {
            Ok(t) => t,
            Err(_) => {
                out.push(Action::RecordDetection { offered: None });
                return;
            }
        };
        let pose = self.vehicle.state_at(t);
        let outcome = self.target.on_frame(t, pose.as_ref(), frame);
        let Ok(outcome) = outcome else {
            self.counters.detection_no_pose += u64::from(!frame.boxes.is_empty());
            out.push(Action::RecordDetection { offered: None });
            return;
        };
        out.push(Action::RecordDetection { offered: outcome.offered });
        let Some(step) = outcome.step else { return };
        if let Some(est) = self.target.estimate() {
            self.counters.estimates_recorded += 1;
            out.push(Action::RecordEstimate { t_us: (t * 1e6).round() as u64, est, nis: step.nis, code: step.code });
        }
        if step.lost.is_some() {
            let sup = self.sup.handle(now, supervisor::Event::EstimatorLost);
            self.perform(now, &sup, false, out);
        }
        let event = if step.fused { supervisor::Event::Detection } else { supervisor::Event::FrameWithoutBox };
        let sup = self.sup.handle(now, event);
        self.perform(now, &sup, step.fused, out);
    }

    // ---- the supervisor's actions -------------------------------------------------------

    fn perform(&mut self, now: f64, sup: &supervisor::Actions, box_triggered: bool, out: &mut Actions) {
        for a in sup.iter() {
            match a {
                supervisor::Action::SendSetpoint(cmd) => {
                    let sp = self.setpoint(now, cmd, out);
                    out.push(Action::Setpoint { out: sp, cmd, box_triggered });
                }
                supervisor::Action::RequestMode(goal) => out.push(Action::RequestMode(goal)),
                supervisor::Action::Status(s) => {
                    if matches!(s, Status::Engaged | Status::Rearmed) {
                        // A handover: the first setpoints slew from the vehicle's own motion.
                        self.envelope.reset();
                        if let Some(b) = &mut self.body_rate {
                            b.reset();
                        }
                    }
                    out.push(Action::Status(s));
                }
                supervisor::Action::ResetEstimator => {
                    out.push(Action::RecordReset);
                    self.target.reset();
                }
            }
        }
    }

    /// The vehicle now, if its pose is fresh: the newest samples at most `pose_max_age_s`
    /// old, extrapolated from them by at most the tracker's own limit.
    fn fresh_vehicle(&self, now: f64) -> Option<VehicleState> {
        let (t_newest, _) = self.vehicle.latest()?;
        if now - t_newest > self.cfg.runtime.pose_max_age_s {
            return None;
        }
        self.vehicle.state_at(now).or_else(|| self.vehicle.latest().map(|(_, s)| s))
    }

    /// Computes one setpoint for `cmd` (module doc: ages, home, holds).
    fn setpoint(&mut self, now: f64, cmd: Command, out: &mut Actions) -> SetpointOut {
        let period = 1.0 / self.cfg.runtime.control_rate_hz;
        let dt = self.last_command_s.map_or(period, |t| (now - t).max(0.0));
        self.last_command_s = Some(now);
        let vehicle = self.fresh_vehicle(now);
        let Some(v) = vehicle else {
            self.counters.stale_pose_setpoints += 1;
            if cmd == Command::Track {
                self.hold_because(HoldReason::PoseStale, out);
            }
            return self.stale_pose_setpoint(cmd, dt);
        };
        let wanted = match cmd {
            Command::Track => match self.track_setpoint(now, &v) {
                Ok(sp) => {
                    self.resume(out);
                    Some(sp)
                }
                Err(why) => {
                    self.hold_because(why, out);
                    None
                }
            },
            Command::Hold | Command::ProofOfLife => None,
        };
        let limited = match (cmd, wanted, self.home_ned_m) {
            (Command::ProofOfLife, _, _) => Setpoint::HOLD,
            (_, Some(sp), Some(home)) => self.envelope.limit(sp, &v, home, dt).setpoint,
            (_, _, Some(home)) => self.envelope.hold(&v, home, dt).setpoint,
            (_, _, None) => self.envelope.hold_blind(dt).setpoint,
        };
        let limited = if limited.is_finite() {
            limited
        } else {
            self.counters.non_finite_setpoints += 1;
            Setpoint::HOLD
        };
        self.encode(&limited, &v, dt)
    }

    /// The tracking setpoint from the shadow estimate advanced to `now`, or why not.
    fn track_setpoint(&mut self, now: f64, vehicle: &VehicleState) -> Result<Setpoint, HoldReason> {
        if self.home_ned_m.is_none() {
            return Err(HoldReason::NoHome);
        }
        let est = match self.target.estimate_at(now, vehicle) {
            Ok(Some(e)) => e,
            Ok(None) => return Err(HoldReason::NoEstimate),
            Err(_) => return Err(HoldReason::EstimatorFault),
        };
        let c = self.ibvs.command(&est, vehicle);
        if let Some(f) = c.fault {
            self.counters.controller_faults += 1;
            return Err(HoldReason::Controller(f));
        }
        if c.setpoint.is_finite() {
            Ok(c.setpoint)
        } else {
            Err(HoldReason::Controller(IbvsFault::SolveFailed))
        }
    }

    fn hold_because(&mut self, why: HoldReason, out: &mut Actions) {
        self.counters.track_fell_back_to_hold += 1;
        if self.holding != Some(why) {
            self.holding = Some(why);
            out.push(Action::Notice(Notice::Holding(why)));
        }
    }

    fn resume(&mut self, out: &mut Actions) {
        if self.holding.take().is_some() {
            out.push(Action::Notice(Notice::Resumed));
        }
    }

    /// Without a fresh pose: velocity mode holds (slewed, no boundaries: they would judge a
    /// stale position); body-rate mode levels at the last known yaw.
    fn stale_pose_setpoint(&mut self, cmd: Command, dt: f64) -> SetpointOut {
        match self.cfg.runtime.mode {
            CommandMode::Velocity => {
                let sp = if cmd == Command::ProofOfLife { Setpoint::HOLD } else { self.envelope.hold_blind(dt).setpoint };
                SetpointOut::Velocity(sp)
            }
            CommandMode::BodyRate => {
                if let Some(b) = &mut self.body_rate {
                    b.reset();
                }
                let thrust = self.hold_thrust();
                match self.vehicle.latest() {
                    Some((_, s)) => SetpointOut::Level { yaw_rad: s.yaw_rad(), thrust },
                    // No attitude was ever heard (before the first sample): no yaw to level
                    // at, so zero rates; the autopilot ignores them until it is in
                    // offboard/GUIDED, which a vehicle with no telemetry never is by us.
                    None => SetpointOut::BodyRate { w_b_radps: Vector3::zeros(), thrust },
                }
            }
        }
    }

    /// The thrust that holds altitude: ArduPilot's climb-rate 0.5, PX4's hover thrust.
    fn hold_thrust(&self) -> f64 {
        match self.thrust_semantics() {
            ThrustSemantics::ClimbRate => 0.5,
            ThrustSemantics::Normalised => self.cfg.body_rate.hover_thrust,
        }
    }

    fn encode(&mut self, sp: &Setpoint, vehicle: &VehicleState, dt: f64) -> SetpointOut {
        match (self.cfg.runtime.mode, self.body_rate.as_mut()) {
            (CommandMode::Velocity, _) => SetpointOut::Velocity(*sp),
            (CommandMode::BodyRate, Some(l)) => {
                let o = l.command(sp, vehicle, dt);
                SetpointOut::BodyRate { w_b_radps: o.w_b_radps, thrust: o.thrust }
            }
            (CommandMode::BodyRate, None) => SetpointOut::Level { yaw_rad: vehicle.yaw_rad(), thrust: self.hold_thrust() },
        }
    }

    // ---- what the core asks of the autopilot --------------------------------------------

    fn request_streams(&mut self, now: f64, out: &mut Actions) {
        if self.cfg.telemetry_rate_hz <= 0.0 {
            return;
        }
        self.counters.stream_requests += 1;
        self.rate = RateCheck { window_start_s: None, samples_at_start: 0, requested_at_s: Some(now) };
        out.push(Action::RequestStreams);
    }

    fn request_home(&mut self, now: f64, out: &mut Actions) {
        self.counters.home_requests += 1;
        self.home_requested_s = Some(now);
        out.push(Action::RequestHome);
    }

    fn check_home(&mut self, now: f64, out: &mut Actions) {
        let link_up = self.sup.phase() != Phase::WaitingForLink;
        let due = self.home_requested_s.is_some_and(|t| now - t >= Self::HOME_RETRY_S);
        if link_up && self.home_ned_m.is_none() && due {
            self.request_home(now, out);
        }
    }

    /// Compares the pose samples' rate over a window with the rate asked (module doc).
    fn check_telemetry(&mut self, now: f64, out: &mut Actions) {
        let asked = self.cfg.telemetry_rate_hz;
        let window = self.cfg.runtime.telemetry_check_s;
        if asked <= 0.0 || self.sup.phase() == Phase::WaitingForLink {
            return;
        }
        // The slower of the two streams decides.
        let c = self.vehicle.counters();
        let samples = c.attitude_samples.min(c.position_samples);
        let Some(start) = self.rate.window_start_s else {
            // The first window starts once the request has had time to act.
            if self.rate.requested_at_s.is_none_or(|t| now - t >= 1.0) {
                self.rate.window_start_s = Some(now);
                self.rate.samples_at_start = samples;
            }
            return;
        };
        if now - start < window {
            return;
        }
        let measured_hz = (samples - self.rate.samples_at_start) as f64 / (now - start);
        self.rate.window_start_s = Some(now);
        self.rate.samples_at_start = samples;
        if measured_hz < self.cfg.runtime.telemetry_min_fraction * asked {
            out.push(Action::Notice(Notice::TelemetryLow { measured_hz }));
            self.request_streams(now, out);
        }
    }
}

/// The supervisor's view of a `custom_mode` of `vehicle` (its class decides the numbers:
/// ArduPilot's 4 is GUIDED on a Copter, HOLD on a Rover).
pub fn vehicle_mode(vehicle: Vehicle, custom_mode: u32) -> VehicleMode {
    if vehicle.is_commandable(custom_mode) {
        VehicleMode::Guided
    } else if Some(custom_mode) == vehicle.custom_mode_for(ModeRequest::Land) {
        VehicleMode::Land
    } else if Some(custom_mode) == vehicle.custom_mode_for(ModeRequest::Rtl) {
        VehicleMode::Return
    } else {
        VehicleMode::Other(custom_mode)
    }
}

/// The level attitude (zero roll and pitch) at `yaw_rad`, body → NED.
pub fn level_attitude(yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad)
}
