//! The flight core's safety rules, driven event by event on its own clock (no sockets, no
//! sleeps): every input has an age, only the operator hands over control, the hold never
//! climbs, unsupported vehicles are refused, a frame's work is capped, and the detector's
//! capture times follow steps of the wall clock.

use boxtrack::camera::Intrinsics;
use boxtrack::detection::{Candidate, DetectionConfig, Frame, Receipt, TimeSource, Validator};
use boxtrack::flight::{Action, Actions, CoreConfig, Event, FlightCore, HoldReason, Notice, SetpointOut};
use boxtrack::link::dialect::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, ATTITUDE_DATA, HEARTBEAT_DATA, HOME_POSITION_DATA,
    LOCAL_POSITION_NED_DATA,
};
use boxtrack::runtime::config::{CommandMode, RunConfig};
use boxtrack::runtime::supervisor::{Engagement, Latch, Status};

const PX4_POSCTL: u32 = 3 << 16;
const PX4_OFFBOARD: u32 = 6 << 16;
/// The core's clock at the first event (µs; reads as a UNIX time, as in `run`).
const T0_US: u64 = 1_765_584_000_000_000;
const TICK_US: u64 = 20_000;

fn heartbeat(custom_mode: u32, mavtype: MavType) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn quad(custom_mode: u32) -> MavMessage {
    heartbeat(custom_mode, MavType::MAV_TYPE_QUADROTOR)
}

/// A hovering vehicle `alt_m` above home, facing north.
fn telemetry(t_us: u64, alt_m: f32) -> [MavMessage; 2] {
    let time_boot_ms = ((t_us - T0_US) / 1000) as u32 + 10_000;
    [
        MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms, ..Default::default() }),
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { time_boot_ms, z: -alt_m, ..Default::default() }),
    ]
}

fn home() -> MavMessage {
    MavMessage::HOME_POSITION(HOME_POSITION_DATA { q: [1.0, 0.0, 0.0, 0.0], ..Default::default() })
}

/// The paper's car 5.5 m ahead of a level forward camera, 60 px right of the centre (so
/// tracking yaws right).
fn car_frame(t_us: u64) -> Frame {
    let t = t_us as f64 * 1e-6;
    let bbox = boxtrack::camera::BoxPx { x0: 221.0, y0: 188.5, x1: 540.0, y1: 292.5 };
    Frame {
        t_capture_unix_s: t,
        t_receipt_unix_s: t,
        time_source: TimeSource::Capture,
        boxes: vec![Candidate { bbox, score: 0.9, class: None, id: None }],
    }
}

/// A core, its clock, and everything it said.
struct Harness {
    core: FlightCore,
    t_us: u64,
    said: Vec<Action>,
}

impl Harness {
    fn new(mode: CommandMode) -> Self {
        let mut cfg = RunConfig::default();
        cfg.runtime.mode = mode;
        Self { core: FlightCore::new(CoreConfig::from_run(&cfg)).unwrap(), t_us: T0_US, said: Vec::new() }
    }

    fn feed(&mut self, event: Event<'_>) -> Actions {
        let a = self.core.handle(self.t_us, event);
        self.said.extend(a.iter());
        a
    }

    fn ap(&mut self, msg: &MavMessage) -> Actions {
        self.feed(Event::Autopilot(msg))
    }

    /// One control period: telemetry (if `telemetry`), a box (if `boxes`), the tick.
    /// Returns the setpoints sent in it.
    fn period(&mut self, telemetry_on: bool, boxes: bool, alt_m: f32) -> Vec<SetpointOut> {
        self.t_us += TICK_US;
        let mut out = Vec::new();
        if telemetry_on {
            for m in telemetry(self.t_us, alt_m) {
                out.extend(setpoints(&self.ap(&m)));
            }
        }
        if (self.t_us - T0_US) % 1_000_000 < TICK_US {
            // The heartbeat keeps coming: only the pose stops.
            let hb = self.last_mode_heartbeat();
            out.extend(setpoints(&self.ap(&hb)));
        }
        if boxes {
            let f = car_frame(self.t_us);
            out.extend(setpoints(&self.feed(Event::Detections(&f))));
        }
        out.extend(setpoints(&self.feed(Event::Tick)));
        out
    }

    fn last_mode_heartbeat(&self) -> MavMessage {
        let guided = matches!(self.core.engagement(), Engagement::Engaged);
        quad(if guided { PX4_OFFBOARD } else { PX4_POSCTL })
    }

    /// Link up in position mode, home known, then the operator's switch to offboard.
    fn engaged(mode: CommandMode, alt_m: f32) -> Self {
        let mut h = Self::new(mode);
        h.ap(&quad(PX4_POSCTL));
        h.ap(&home());
        h.period(true, false, alt_m);
        h.ap(&quad(PX4_OFFBOARD));
        assert_eq!(h.core.engagement(), Engagement::Engaged);
        h
    }

    fn notices(&self) -> Vec<Notice> {
        self.said.iter().filter_map(|a| if let Action::Notice(n) = a { Some(*n) } else { None }).collect()
    }

    fn statuses(&self) -> Vec<Status> {
        self.said.iter().filter_map(|a| if let Action::Status(s) = a { Some(*s) } else { None }).collect()
    }
}

fn setpoints(a: &Actions) -> Vec<SetpointOut> {
    a.iter().filter_map(|x| if let Action::Setpoint { out, .. } = x { Some(out) } else { None }).collect()
}

fn velocity(sp: &SetpointOut) -> [f64; 4] {
    let SetpointOut::Velocity(v) = sp else { panic!("not a velocity setpoint: {sp:?}") };
    [v.v_ned_mps.x, v.v_ned_mps.y, v.v_ned_mps.z, v.yaw_rate_radps]
}

#[test]
fn a_stale_pose_holds_in_velocity_mode_and_says_why() {
    let mut h = Harness::engaged(CommandMode::Velocity, 10.0);
    for _ in 0..100 {
        h.period(true, true, 10.0);
    }
    let moving = h.period(true, true, 10.0);
    assert!(velocity(moving.last().unwrap()).iter().any(|v| v.abs() > 1e-3), "tracking moves: {moving:?}");
    // Telemetry stops; heartbeats and boxes go on.
    let mut after = Vec::new();
    for _ in 0..150 {
        after.push(h.period(false, true, 10.0));
    }
    // Within pose_max_age_s (0.3 s = 15 periods) the holds have begun, slewing to zero...
    let late: Vec<_> = after[40..].iter().flatten().collect();
    assert!(!late.is_empty(), "setpoints keep streaming");
    assert!(late.iter().all(|sp| velocity(sp) == [0.0; 4]), "stale pose: only the zero hold, got {late:?}");
    assert!(h.notices().contains(&Notice::Holding(HoldReason::PoseStale)));
    assert!(h.core.counters().stale_pose_setpoints >= 100);
    // Telemetry back: tracking resumes and the GCS hears it.
    for _ in 0..20 {
        h.period(true, true, 10.0);
    }
    assert!(h.notices().contains(&Notice::Resumed));
    assert_eq!(h.core.holding(), None);
}

#[test]
fn a_stale_pose_levels_in_body_rate_mode() {
    let mut h = Harness::engaged(CommandMode::BodyRate, 10.0);
    for _ in 0..50 {
        h.period(true, true, 10.0);
    }
    let before = h.period(true, true, 10.0);
    assert!(matches!(before.last(), Some(SetpointOut::BodyRate { .. })), "{before:?}");
    let mut after = Vec::new();
    for _ in 0..100 {
        after.extend(h.period(false, true, 10.0));
    }
    let late = &after[after.len() - 50..];
    for sp in late {
        let SetpointOut::Level { yaw_rad, thrust } = sp else { panic!("stale pose must level, got {sp:?}") };
        assert!(yaw_rad.abs() < 1e-6, "at the last known yaw (north)");
        assert_eq!(*thrust, 0.5, "PX4's altitude-holding hover thrust (body_rate.hover_thrust default)");
    }
}

#[test]
fn a_vehicle_already_in_offboard_at_start_is_not_taken_until_the_operator_reselects() {
    let mut h = Harness::new(CommandMode::Velocity);
    h.ap(&quad(PX4_OFFBOARD));
    h.ap(&home());
    assert_eq!(h.core.engagement(), Engagement::Latched(Latch::StartedInGuided));
    assert!(h.statuses().contains(&Status::Latched(Latch::StartedInGuided)));
    // Boxes and heartbeats in offboard: nothing is sent (a setpoint there would fly).
    let mut sent = 0;
    for i in 0..200 {
        h.t_us += TICK_US;
        for m in telemetry(h.t_us, 10.0) {
            sent += setpoints(&h.ap(&m)).len();
        }
        if i % 50 == 0 {
            sent += setpoints(&h.ap(&quad(PX4_OFFBOARD))).len();
        }
        let f = car_frame(h.t_us);
        sent += setpoints(&h.feed(Event::Detections(&f))).len();
        sent += setpoints(&h.feed(Event::Tick)).len();
    }
    assert_eq!(sent, 0, "nothing may be streamed to a vehicle boxtrack did not get from the operator");
    // The operator switches out (the zeros resume) and back: now it is a handover.
    h.ap(&quad(PX4_POSCTL));
    let zeros = h.period(true, true, 10.0);
    assert!(zeros.iter().all(|sp| velocity(sp) == [0.0; 4]) && !zeros.is_empty(), "{zeros:?}");
    h.ap(&quad(PX4_OFFBOARD));
    assert_eq!(h.core.engagement(), Engagement::Engaged);
    assert!(h.statuses().contains(&Status::Rearmed));
}

#[test]
fn a_rover_is_refused_at_identification_and_never_streamed_to() {
    let mut h = Harness::new(CommandMode::Velocity);
    let rover = heartbeat(PX4_OFFBOARD, MavType::MAV_TYPE_GROUND_ROVER);
    let mut sent = 0;
    for i in 0..200 {
        h.t_us += TICK_US;
        if i % 50 == 0 {
            sent += setpoints(&h.ap(&rover)).len();
        }
        for m in telemetry(h.t_us, 0.0) {
            sent += setpoints(&h.ap(&m)).len();
        }
        sent += setpoints(&h.feed(Event::Tick)).len();
    }
    assert_eq!(sent, 0);
    let refused: Vec<_> = h.notices().into_iter().filter(|n| matches!(n, Notice::Unsupported(_))).collect();
    assert_eq!(refused.len(), 1, "said once: {refused:?}");
    assert!(refused[0].to_string().contains("GROUND_ROVER"), "{}", refused[0]);
}

#[test]
fn engaging_on_the_ground_never_commands_a_climb() {
    // On the ground (0 m, below the 2 m floor): engaged, no target, then a lost target.
    let mut h = Harness::engaged(CommandMode::Velocity, 0.0);
    let mut all = Vec::new();
    for _ in 0..100 {
        all.extend(h.period(true, false, 0.0));
    }
    assert!(!all.is_empty());
    for sp in &all {
        assert!(velocity(sp)[2] >= 0.0, "a hold on the ground must not climb: {sp:?}");
    }
}

#[test]
fn without_home_position_tracking_holds_and_says_so() {
    let mut h = Harness::new(CommandMode::Velocity);
    h.ap(&quad(PX4_POSCTL));
    h.period(true, false, 10.0);
    h.ap(&quad(PX4_OFFBOARD));
    let requested = h.said.iter().filter(|a| matches!(a, Action::RequestHome)).count();
    assert_eq!(requested, 1, "home is asked for at identification");
    let mut all = Vec::new();
    for _ in 0..300 {
        all.extend(h.period(true, true, 10.0));
    }
    assert!(all.iter().all(|sp| velocity(sp) == [0.0; 4]));
    assert!(h.notices().contains(&Notice::Holding(HoldReason::NoHome)));
    assert!(h.said.iter().filter(|a| matches!(a, Action::RequestHome)).count() >= 2, "and asked for again");
    h.ap(&home());
    let mut moving = false;
    for _ in 0..50 {
        moving |= h.period(true, true, 10.0).iter().any(|sp| velocity(sp).iter().any(|v| v.abs() > 1e-3));
    }
    assert!(moving, "with home known, tracking flies");
}

#[test]
fn low_telemetry_is_asked_for_again() {
    let mut cfg = RunConfig::default();
    cfg.link.telemetry_rate_hz = 50.0;
    let mut h = Harness { core: FlightCore::new(CoreConfig::from_run(&cfg)).unwrap(), t_us: T0_US, said: Vec::new() };
    h.ap(&quad(PX4_POSCTL));
    let first = h.said.iter().filter(|a| matches!(a, Action::RequestStreams)).count();
    assert_eq!(first, 1, "asked for at identification");
    // 10 Hz arrives instead of 50.
    for i in 0..300 {
        h.t_us += TICK_US;
        if i % 5 == 0 {
            for m in telemetry(h.t_us, 10.0) {
                h.ap(&m);
            }
        }
        if i % 50 == 0 {
            h.ap(&quad(PX4_POSCTL));
        }
        h.feed(Event::Tick);
    }
    assert!(h.said.iter().filter(|a| matches!(a, Action::RequestStreams)).count() >= 2);
    assert!(h.notices().iter().any(|n| matches!(n, Notice::TelemetryLow { measured_hz } if (*measured_hz - 10.0).abs() < 1.0)));
}

#[test]
fn a_flood_of_boxes_is_capped_per_frame_and_still_tracks_the_target() {
    let mut h = Harness::engaged(CommandMode::Velocity, 10.0);
    for _ in 0..20 {
        h.period(true, true, 10.0);
    }
    // 900 candidates: clutter around the image, the real car among the first 32.
    h.t_us += TICK_US;
    let mut f = car_frame(h.t_us);
    let car = f.boxes[0].clone();
    f.boxes = (0..900)
        .map(|i| {
            let mut c = car.clone();
            let dx = ((i * 37) % 300) as f64 - 150.0;
            c.bbox.x0 = (c.bbox.x0 + dx).max(0.0);
            c.bbox.x1 = (c.bbox.x1 + dx).min(640.0);
            c
        })
        .collect();
    f.boxes[7] = car;
    for m in telemetry(h.t_us, 10.0) {
        h.ap(&m);
    }
    let a = h.feed(Event::Detections(&f));
    let offered = a.iter().find_map(|x| if let Action::RecordDetection { offered } = x { Some(offered) } else { None });
    assert_eq!(offered, Some(Some(7)), "the car, by the gate");
    assert_eq!(h.core.target().counters().boxes_capped, 900 - 32);
}

/// The detector stamps with this machine's wall clock; ntpd steps it by ±0.2, ±0.5, ±5 s.
/// Mapped at receipt with the wall clock's offset from the runtime's clock, every frame
/// keeps its true capture time on the runtime's clock, except the one captured before a step
/// and received after it (misplaced by the step, or dropped as stale or ahead).
#[test]
fn capture_times_follow_steps_of_the_wall_clock() {
    let mut cfg = DetectionConfig::default();
    cfg.max_age_s = 0.5;
    let mut v = Validator::new(cfg, &Intrinsics::default());
    let latency_s = 0.03;
    let mut wall_minus_mono_s = 1_765_584_000.0;
    let mut accepted = 0;
    for (i, step_s) in [0.2, -0.2, 0.5, -0.5, 5.0, -5.0].iter().enumerate() {
        for k in 0..50 {
            let t_capture_mono = (i * 50 + k) as f64 * 0.02 + 100.0;
            // The step happens between this frame's capture and its receipt, for the first.
            let stamp_wall = t_capture_mono + wall_minus_mono_s;
            if k == 0 {
                wall_minus_mono_s += step_s;
            }
            let rx = Receipt { t_s: t_capture_mono + latency_s, wall_minus_runtime_s: wall_minus_mono_s };
            let datagram = format!(r#"{{"t": {stamp_wall:.6}, "detections": []}}"#);
            match v.datagram_at(datagram.as_bytes(), rx) {
                Ok(f) => {
                    accepted += 1;
                    // The frame straddling the step is misplaced by exactly the step (the one
                    // residual; an older one is then refused by the core as out of order).
                    let expected = if k == 0 { t_capture_mono - step_s } else { t_capture_mono };
                    assert!((f.t_capture_unix_s - expected).abs() < 2e-6, "step {step_s}: frame {k} mapped to {} for {t_capture_mono}", f.t_capture_unix_s);
                }
                Err(r) => assert_eq!(k, 0, "step {step_s}: frame {k} dropped ({r:?})"),
            }
        }
    }
    assert!(accepted >= 6 * 49, "{accepted}");
}

#[test]
fn an_ardupilot_copter_already_in_guided_at_start_is_not_taken_either() {
    let mut h = Harness::new(CommandMode::Velocity);
    let guided = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 4, // Copter GUIDED
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    h.ap(&guided);
    h.ap(&home());
    let mut sent = 0;
    for _ in 0..100 {
        h.t_us += TICK_US;
        for m in telemetry(h.t_us, 10.0) {
            sent += setpoints(&h.ap(&m)).len();
        }
        let f = car_frame(h.t_us);
        sent += setpoints(&h.feed(Event::Detections(&f))).len();
        sent += setpoints(&h.feed(Event::Tick)).len();
    }
    assert_eq!(h.core.engagement(), Engagement::Latched(Latch::StartedInGuided));
    assert_eq!(sent, 0, "a setpoint in GUIDED would fly");
}
