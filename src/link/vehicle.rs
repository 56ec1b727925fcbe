//! The vehicle as the autopilot reports it: mode, armed state, and a short pose history so a
//! detection can use the pose at its capture time.
//!
//! Owns: `VehicleTracker` (fed with decoded autopilot messages and their receipt time), the
//! mapping of the autopilot's `time_boot_ms` onto the companion clock (`BootClock`), the pose
//! history and its interpolation, and the list of streams we ask the autopilot for.
//! Must never: do I/O or read a clock (every time is an argument), or return a non-finite
//! state (non-finite telemetry is counted and dropped).
//!
//! # Clock
//! All times here are **companion UNIX seconds** (`f64`), the clock detection capture times
//! use, so `state_at(t_capture)` needs no conversion. Each ATTITUDE / ATTITUDE_QUATERNION /
//! LOCAL_POSITION_NED sample is stamped with its own `time_boot_ms` mapped to that clock by
//! `BootClock`, a `clock::ClockMap` (see its module doc): the lower envelope of
//! `t_receipt − time_boot_ms` (the fastest samples bound the offset best, since delay is never
//! negative) with a fitted drift, re-anchored at once on an autopilot reboot (`time_boot_ms`
//! going back by more than 5 s) or a forward step, and after 5 samples in a row on a
//! backward one (a companion clock step looks like a remote step of the opposite sign). A
//! re-anchoring clears the pose history (counted in `clock_resets`). A TIMESYNC round trip
//! (`timesync_sample`) sets the offset directly when its round trip is short. Messages
//! with `time_boot_ms = 0` are stamped with their receipt time.
//!
//! # Public API
//! - `VehicleConfig { history_s, max_extrapolation_s }`, `VehicleTracker::new(cfg)`,
//!   `with_autopilot_override(Option<Autopilot>)`
//! - `handle(t_rx_unix_s, &MavMessage) -> bool` (true if the message was used): HEARTBEAT,
//!   ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, TIMESYNC replies
//! - `timesync_sample(t_send_unix_s, t_recv_unix_s, tc1_ns)`: a TIMESYNC reply to our request
//! - `heartbeat() -> Option<&HeartbeatInfo>` (`HeartbeatInfo::identify() -> Result<Vehicle,
//!   Unsupported>` from its flavour and `mav_type`), `heartbeat_age_s(now)`,
//!   `mode() -> Option<Mode>` (decoded with the vehicle's class), `is_commandable()` (only a
//!   supported class), `armed()`
//! - `state_at(t_unix_s) -> Option<VehicleState>` (slerp / linear inside the history; hold or
//!   constant-rate extrapolation up to `max_extrapolation_s` outside it; `None` beyond)
//! - `latest() -> Option<(f64, VehicleState)>`, `counters()`
//! - `StreamRates`, `stream_requests(&StreamRates) -> Vec<(u32, f32)>` (message id, interval µs),
//!   `stream_request_messages(target, &StreamRates) -> Vec<MavMessage>`

use std::collections::VecDeque;

use mavlink::dialects::ardupilotmega::{MavMessage, MavModeFlag, MavState, MavType};
use mavlink::MessageData;
use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, LOCAL_POSITION_NED_DATA};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::flavour::{Autopilot, Mode, Unsupported, Vehicle};
use super::messages::{set_message_interval, Target};
use crate::clock::{ClockMap, MapQuality};
use crate::config::{ConfigError, ConfigErrors, Validate};
use crate::geometry::VehicleState;

/// Pose history settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleConfig {
    /// How much pose history to keep (s). Must exceed the detector's latency. Default 2.
    pub history_s: f64,
    /// How far outside the history a pose may be extrapolated (s). Default 0.1.
    pub max_extrapolation_s: f64,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self { history_s: 2.0, max_extrapolation_s: 0.1 }
    }
}

impl Validate for VehicleConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "history_s", self.history_s, 0.1, 60.0));
        errors.check(ConfigError::in_range(key, "max_extrapolation_s", self.max_extrapolation_s, 0.0, 1.0));
    }
}

/// The last HEARTBEAT of the autopilot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeartbeatInfo {
    /// Flavour (from the heartbeat, or the configured override); `None` if unsupported.
    pub autopilot: Option<Autopilot>,
    /// `HEARTBEAT.type`: with the flavour, it fixes the vehicle class and its mode numbers.
    pub mav_type: MavType,
    pub custom_mode: u32,
    pub base_mode: MavModeFlag,
    pub armed: bool,
    pub system_status: MavState,
    /// Receipt time (companion UNIX s).
    pub t_unix_s: f64,
}

impl HeartbeatInfo {
    /// The vehicle boxtrack may command, or why not (`Vehicle::identify`).
    pub fn identify(&self) -> Result<Vehicle, Unsupported> {
        Vehicle::identify(self.autopilot, self.mav_type)
    }

    /// The vehicle as a mode decoder, supported or not; `None` if flavour or class is unknown.
    pub fn classify(&self) -> Option<Vehicle> {
        Vehicle::classify(self.autopilot?, self.mav_type)
    }
}

/// Counters of telemetry the tracker refused.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VehicleCounters {
    pub attitude_samples: u64,
    pub position_samples: u64,
    pub non_finite: u64,
    pub clock_resets: u64,
}

/// Maps the autopilot's `time_boot_ms` onto the companion clock (module doc, "Clock"): a
/// `clock::ClockMap` with the default settings, fed in seconds.
#[derive(Debug, Clone, Default)]
pub struct BootClock {
    map: ClockMap,
}

impl BootClock {
    /// Current offset (companion s − autopilot boot s), if known.
    pub fn offset_s(&self) -> Option<f64> {
        self.map.offset_s()
    }

    /// The mapping underneath (drift estimate, re-anchorings).
    pub fn map(&self) -> &ClockMap {
        &self.map
    }

    /// Feeds one message stamped `boot_ms` received at `t_rx_s`; returns its companion time.
    /// The second value is true when the mapping was re-anchored (reboot, clock step).
    /// `boot_ms == 0` (unset) and a non-finite `t_rx_s` are passed through untouched.
    pub fn observe(&mut self, t_rx_s: f64, boot_ms: u32) -> (f64, bool) {
        if boot_ms == 0 {
            return (t_rx_s, false);
        }
        match self.map.observe(t_rx_s, boot_ms as f64 * 1e-3) {
            Some(m) => (m.t_local_s, m.quality == MapQuality::Reanchored),
            None => (t_rx_s, false),
        }
    }

    /// A TIMESYNC reply: our request left at `t_send_s` and came back at `t_recv_s`
    /// (companion s); the autopilot's boot clock read `tc1_ns` in between.
    /// Returns whether the sample was used (`ClockMap::round_trip`).
    pub fn timesync_sample(&mut self, t_send_s: f64, t_recv_s: f64, tc1_ns: i64) -> bool {
        tc1_ns > 0 && self.map.round_trip(t_send_s, t_recv_s, tc1_ns as f64 * 1e-9)
    }
}

#[derive(Debug, Clone, Copy)]
struct AttSample {
    q_nb: UnitQuaternion<f64>,
    w_b_radps: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct PosSample {
    r_ned_m: Vector3<f64>,
    v_ned_mps: Vector3<f64>,
}

trait Sample: Copy {
    fn interpolate(&self, other: &Self, s: f64) -> Self;
    fn extrapolate(&self, dt_s: f64) -> Self;
}

impl Sample for AttSample {
    fn interpolate(&self, other: &Self, s: f64) -> Self {
        // Take the short way round: q and −q are the same rotation.
        let mut b = other.q_nb;
        if self.q_nb.coords.dot(&b.coords) < 0.0 {
            b = UnitQuaternion::new_unchecked(-b.into_inner());
        }
        let q_nb = self.q_nb.try_slerp(&b, s, 1e-9).unwrap_or(if s < 0.5 { self.q_nb } else { b });
        AttSample { q_nb, w_b_radps: self.w_b_radps.lerp(&other.w_b_radps, s) }
    }
    fn extrapolate(&self, dt_s: f64) -> Self {
        // Body rates: q_nb(t + dt) = q_nb(t) exp(w_b dt).
        AttSample {
            q_nb: self.q_nb * UnitQuaternion::from_scaled_axis(self.w_b_radps * dt_s),
            w_b_radps: self.w_b_radps,
        }
    }
}

impl Sample for PosSample {
    fn interpolate(&self, other: &Self, s: f64) -> Self {
        PosSample { r_ned_m: self.r_ned_m.lerp(&other.r_ned_m, s), v_ned_mps: self.v_ned_mps.lerp(&other.v_ned_mps, s) }
    }
    fn extrapolate(&self, dt_s: f64) -> Self {
        PosSample { r_ned_m: self.r_ned_m + self.v_ned_mps * dt_s, v_ned_mps: self.v_ned_mps }
    }
}

/// Time-ordered samples over the last `span_s` seconds.
#[derive(Debug, Clone)]
struct History<T> {
    items: VecDeque<(f64, T)>,
}

impl<T: Sample> History<T> {
    const CAP: usize = 2048;

    fn new() -> Self {
        Self { items: VecDeque::with_capacity(256) }
    }

    fn clear(&mut self) {
        self.items.clear();
    }

    fn insert(&mut self, t: f64, v: T, span_s: f64) {
        match self.items.back() {
            Some(&(last, _)) if t < last => {
                let i = self.items.partition_point(|&(ti, _)| ti < t);
                if self.items.get(i).is_some_and(|&(ti, _)| ti == t) {
                    self.items[i].1 = v;
                } else {
                    self.items.insert(i, (t, v));
                }
            }
            Some(&(last, _)) if t == last => {
                self.items.back_mut().expect("non-empty").1 = v;
            }
            _ => self.items.push_back((t, v)),
        }
        let newest = self.items.back().expect("non-empty").0;
        while self.items.len() > Self::CAP || self.items.front().is_some_and(|&(ti, _)| ti < newest - span_s) {
            self.items.pop_front();
        }
    }

    fn latest(&self) -> Option<(f64, T)> {
        self.items.back().copied()
    }

    fn at(&self, t: f64, margin_s: f64) -> Option<T> {
        let &(t0, first) = self.items.front()?;
        let &(t1, last) = self.items.back()?;
        if t < t0 {
            return (t0 - t <= margin_s).then_some(first);
        }
        if t >= t1 {
            return (t - t1 <= margin_s).then(|| last.extrapolate(t - t1));
        }
        let i = self.items.partition_point(|&(ti, _)| ti <= t);
        let (ta, a) = self.items[i - 1];
        let (tb, b) = self.items[i];
        Some(a.interpolate(&b, (t - ta) / (tb - ta)))
    }
}

/// The vehicle's state from its telemetry.
#[derive(Debug, Clone)]
pub struct VehicleTracker {
    cfg: VehicleConfig,
    autopilot_override: Option<Autopilot>,
    heartbeat: Option<HeartbeatInfo>,
    clock: BootClock,
    attitude: History<AttSample>,
    position: History<PosSample>,
    counters: VehicleCounters,
}

fn all_finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn v3(x: f32, y: f32, z: f32) -> Vector3<f64> {
    Vector3::new(x as f64, y as f64, z as f64)
}

impl VehicleTracker {
    pub fn new(cfg: VehicleConfig) -> Self {
        Self {
            cfg,
            autopilot_override: None,
            heartbeat: None,
            clock: BootClock::default(),
            attitude: History::new(),
            position: History::new(),
            counters: VehicleCounters::default(),
        }
    }

    /// Forces the flavour instead of trusting HEARTBEAT.autopilot.
    pub fn with_autopilot_override(mut self, autopilot: Option<Autopilot>) -> Self {
        self.autopilot_override = autopilot;
        self
    }

    pub fn counters(&self) -> VehicleCounters {
        self.counters
    }

    pub fn clock(&self) -> &BootClock {
        &self.clock
    }

    /// Feeds one message from the autopilot received at `t_rx_unix_s`.
    pub fn handle(&mut self, t_rx_unix_s: f64, msg: &MavMessage) -> bool {
        match msg {
            MavMessage::HEARTBEAT(h) => {
                self.heartbeat = Some(HeartbeatInfo {
                    autopilot: self.autopilot_override.or(Autopilot::from_mav(h.autopilot)),
                    mav_type: h.mavtype,
                    custom_mode: h.custom_mode,
                    base_mode: h.base_mode,
                    armed: h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
                    system_status: h.system_status,
                    t_unix_s: t_rx_unix_s,
                });
                true
            }
            MavMessage::ATTITUDE(a) => self.attitude_euler(t_rx_unix_s, a),
            MavMessage::ATTITUDE_QUATERNION(a) => self.attitude_quaternion(t_rx_unix_s, a),
            MavMessage::LOCAL_POSITION_NED(p) => self.local_position(t_rx_unix_s, p),
            MavMessage::TIMESYNC(ts) => self.timesync_reply(t_rx_unix_s, ts.tc1, ts.ts1),
            _ => false,
        }
    }

    fn stamp(&mut self, t_rx_unix_s: f64, boot_ms: u32) -> f64 {
        let (t, reset) = self.clock.observe(t_rx_unix_s, boot_ms);
        if reset {
            // Samples stamped by the old mapping cannot be compared with new ones.
            self.counters.clock_resets += 1;
            self.attitude.clear();
            self.position.clear();
        }
        t
    }

    fn push_attitude(&mut self, t_rx: f64, boot_ms: u32, q_nb: UnitQuaternion<f64>, w: Vector3<f64>) -> bool {
        let t = self.stamp(t_rx, boot_ms);
        self.attitude.insert(t, AttSample { q_nb, w_b_radps: w }, self.cfg.history_s);
        self.counters.attitude_samples += 1;
        true
    }

    fn attitude_euler(&mut self, t_rx: f64, a: &ATTITUDE_DATA) -> bool {
        if !all_finite(&[a.roll, a.pitch, a.yaw, a.rollspeed, a.pitchspeed, a.yawspeed]) {
            self.counters.non_finite += 1;
            return false;
        }
        let q = UnitQuaternion::from_euler_angles(a.roll as f64, a.pitch as f64, a.yaw as f64);
        self.push_attitude(t_rx, a.time_boot_ms, q, v3(a.rollspeed, a.pitchspeed, a.yawspeed))
    }

    fn attitude_quaternion(&mut self, t_rx: f64, a: &ATTITUDE_QUATERNION_DATA) -> bool {
        let raw = Quaternion::new(a.q1 as f64, a.q2 as f64, a.q3 as f64, a.q4 as f64);
        if !all_finite(&[a.q1, a.q2, a.q3, a.q4, a.rollspeed, a.pitchspeed, a.yawspeed]) || raw.norm() < 0.5 {
            self.counters.non_finite += 1;
            return false;
        }
        let q = UnitQuaternion::from_quaternion(raw);
        self.push_attitude(t_rx, a.time_boot_ms, q, v3(a.rollspeed, a.pitchspeed, a.yawspeed))
    }

    fn local_position(&mut self, t_rx: f64, p: &LOCAL_POSITION_NED_DATA) -> bool {
        if !all_finite(&[p.x, p.y, p.z, p.vx, p.vy, p.vz]) {
            self.counters.non_finite += 1;
            return false;
        }
        let t = self.stamp(t_rx, p.time_boot_ms);
        let s = PosSample { r_ned_m: v3(p.x, p.y, p.z), v_ned_mps: v3(p.vx, p.vy, p.vz) };
        self.position.insert(t, s, self.cfg.history_s);
        self.counters.position_samples += 1;
        true
    }

    /// A TIMESYNC reply to `messages::timesync_request` (which puts our UNIX ns in `ts1`).
    /// Requests from the autopilot (`tc1 = 0`) and replies to someone else's request (a
    /// `ts1` that is not a recent UNIX time of ours) are ignored.
    fn timesync_reply(&mut self, t_rx: f64, tc1_ns: i64, ts1_ns: i64) -> bool {
        let t_send = ts1_ns as f64 * 1e-9;
        if tc1_ns == 0 || !(0.0..10.0).contains(&(t_rx - t_send)) {
            return false;
        }
        self.clock.timesync_sample(t_send, t_rx, tc1_ns)
    }

    /// A TIMESYNC reply to a request we sent at `t_send_unix_s` (our `ts1`), received at
    /// `t_recv_unix_s`, with the autopilot's `tc1` (ns since its boot).
    pub fn timesync_sample(&mut self, t_send_unix_s: f64, t_recv_unix_s: f64, tc1_ns: i64) -> bool {
        self.clock.timesync_sample(t_send_unix_s, t_recv_unix_s, tc1_ns)
    }

    pub fn heartbeat(&self) -> Option<&HeartbeatInfo> {
        self.heartbeat.as_ref()
    }

    /// Seconds since the last heartbeat (`None` before the first).
    pub fn heartbeat_age_s(&self, now_unix_s: f64) -> Option<f64> {
        self.heartbeat.map(|h| now_unix_s - h.t_unix_s)
    }

    /// The mode of the last heartbeat, decoded with the vehicle's class (a Rover's 4 is HOLD);
    /// `None` before a heartbeat or when flavour or class is unknown.
    pub fn mode(&self) -> Option<Mode> {
        let h = self.heartbeat?;
        Some(h.classify()?.mode_of(h.custom_mode))
    }

    /// Whether the last heartbeat shows a vehicle boxtrack commands (a multirotor) in its
    /// setpoint mode: offboard (PX4) or GUIDED (ArduPilot).
    pub fn is_commandable(&self) -> bool {
        self.heartbeat.is_some_and(|h| h.identify().is_ok_and(|v| v.is_commandable(h.custom_mode)))
    }

    pub fn armed(&self) -> bool {
        self.heartbeat.is_some_and(|h| h.armed)
    }

    /// The pose at `t_unix_s`, interpolated (attitude by slerp, position and velocity
    /// linearly); `None` before both attitude and position exist or too far outside them.
    pub fn state_at(&self, t_unix_s: f64) -> Option<VehicleState> {
        let m = self.cfg.max_extrapolation_s;
        let a = self.attitude.at(t_unix_s, m)?;
        let p = self.position.at(t_unix_s, m)?;
        let s = VehicleState { r_ned_m: p.r_ned_m, v_ned_mps: p.v_ned_mps, q_nb: a.q_nb, w_b_radps: a.w_b_radps };
        s.is_finite().then_some(s)
    }

    /// The newest state: at the older of the newest attitude and position samples.
    pub fn latest(&self) -> Option<(f64, VehicleState)> {
        let t = self.attitude.latest()?.0.min(self.position.latest()?.0);
        Some((t, self.state_at(t)?))
    }
}

/// How often to ask for each stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StreamRates {
    /// ATTITUDE rate (Hz). Default 50 (the paper's camera rate).
    pub attitude_hz: f64,
    /// LOCAL_POSITION_NED rate (Hz). Default 50.
    pub position_hz: f64,
}

impl Default for StreamRates {
    fn default() -> Self {
        Self { attitude_hz: 50.0, position_hz: 50.0 }
    }
}

impl Validate for StreamRates {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "attitude_hz", self.attitude_hz, 1.0, 400.0));
        errors.check(ConfigError::in_range(key, "position_hz", self.position_hz, 1.0, 400.0));
    }
}

/// `(message id, interval µs)` for each stream the tracker needs. HEARTBEAT always streams.
pub fn stream_requests(rates: &StreamRates) -> Vec<(u32, f32)> {
    vec![
        (ATTITUDE_DATA::ID, (1e6 / rates.attitude_hz) as f32),
        (LOCAL_POSITION_NED_DATA::ID, (1e6 / rates.position_hz) as f32),
    ]
}

/// The SET_MESSAGE_INTERVAL commands for `stream_requests`.
pub fn stream_request_messages(target: Target, rates: &StreamRates) -> Vec<MavMessage> {
    stream_requests(rates).into_iter().map(|(id, us)| set_message_interval(target, id, us)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages::heartbeat;
    use mavlink::dialects::ardupilotmega::{MavAutopilot, MavType, HEARTBEAT_DATA};
    use std::f64::consts::FRAC_PI_2;

    const T0: f64 = 1_765_584_000.0;

    fn att(boot_ms: u32, yaw: f32, yawspeed: f32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: boot_ms,
            roll: 0.0,
            pitch: 0.0,
            yaw,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed,
        })
    }

    fn pos(boot_ms: u32, x: f32, vx: f32) -> MavMessage {
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: boot_ms,
            x,
            y: 0.0,
            z: -10.0,
            vx,
            vy: 0.0,
            vz: 0.0,
        })
    }

    fn ap_heartbeat(autopilot: MavAutopilot, custom_mode: u32, armed: bool) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: if armed { MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED } else { MavModeFlag::empty() },
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn heartbeat_gives_mode_armed_and_flavour() {
        let mut v = VehicleTracker::new(VehicleConfig::default());
        assert!(!v.is_commandable());
        v.handle(T0, &ap_heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, 393_216, true));
        assert_eq!(v.mode().unwrap().name(), "OFFBOARD");
        assert!(v.is_commandable() && v.armed());
        assert_eq!(v.heartbeat_age_s(T0 + 1.5), Some(1.5));
        v.handle(T0 + 1.0, &ap_heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, 5, false));
        assert_eq!(v.mode().unwrap().name(), "LOITER");
        assert!(!v.is_commandable() && !v.armed());
        // An override wins over the heartbeat's claim.
        let mut v = VehicleTracker::new(VehicleConfig::default()).with_autopilot_override(Some(Autopilot::ArduPilot));
        v.handle(T0, &ap_heartbeat(MavAutopilot::MAV_AUTOPILOT_GENERIC, 4, false));
        assert!(v.is_commandable());
        // Our own heartbeat type is not an autopilot.
        let mut v = VehicleTracker::new(VehicleConfig::default());
        v.handle(T0, &heartbeat());
        assert!(v.mode().is_none());
    }

    #[test]
    fn a_rover_in_hold_is_decoded_as_hold_and_never_commandable() {
        let rover_hb = |custom_mode| {
            let MavMessage::HEARTBEAT(mut h) = ap_heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode, true)
            else {
                unreachable!()
            };
            h.mavtype = MavType::MAV_TYPE_GROUND_ROVER;
            MavMessage::HEARTBEAT(h)
        };
        let mut v = VehicleTracker::new(VehicleConfig::default());
        v.handle(T0, &rover_hb(4));
        let hb = v.heartbeat().unwrap();
        assert_eq!(hb.mav_type, MavType::MAV_TYPE_GROUND_ROVER);
        assert_eq!(v.mode().unwrap().name(), "HOLD");
        assert!(!v.is_commandable());
        let err = hb.identify().unwrap_err();
        assert!(err.to_string().contains("GROUND_ROVER"), "{err}");
        // Even in its own GUIDED (15) a rover is not commanded.
        v.handle(T0 + 1.0, &rover_hb(15));
        assert!(v.mode().unwrap().is_guided() && !v.is_commandable());
        // A quadrotor in 4 is.
        v.handle(T0 + 2.0, &ap_heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, 4, true));
        assert!(v.is_commandable());
        assert_eq!(v.heartbeat().unwrap().identify(), Ok(crate::link::flavour::Vehicle::copter(Autopilot::ArduPilot)));
    }

    /// Feeds 50 Hz telemetry with a known delay and a yaw turning at 0.5 rad/s.
    fn turning_tracker(delay_s: f64) -> VehicleTracker {
        let mut v = VehicleTracker::new(VehicleConfig::default());
        for k in 0..100u32 {
            let boot_ms = 10_000 + 20 * k;
            let t_boot = boot_ms as f64 * 1e-3;
            // Jitter on top of the fixed delay: the minimum is the fixed delay.
            let jitter = if k % 3 == 0 { 0.0 } else { 0.004 * (k % 7) as f64 };
            let t_rx = T0 + t_boot + delay_s + jitter;
            v.handle(t_rx, &att(boot_ms, (0.5 * (t_boot - 10.0)) as f32, 0.5));
            v.handle(t_rx, &pos(boot_ms, (2.0 * (t_boot - 10.0)) as f32, 2.0));
        }
        v
    }

    #[test]
    fn boot_clock_takes_the_fastest_sample() {
        let v = turning_tracker(0.015);
        let off = v.clock().offset_s().unwrap();
        assert!((off - (T0 + 0.015)).abs() < 1e-6, "offset {off}");
    }

    #[test]
    fn state_at_interpolates_between_samples() {
        let delay = 0.015;
        let v = turning_tracker(delay);
        // Companion time of autopilot boot time 10.51 s (between the 10.50 and 10.52 samples).
        let t = T0 + delay + 10.51;
        let s = v.state_at(t).unwrap();
        // Constant delay: the envelope is exact (no drift fitted yet on 1 s of data).
        assert!((s.r_ned_m.x - 2.0 * 0.51).abs() < 1e-4, "x {}", s.r_ned_m.x);
        assert!((s.yaw_rad() - 0.5 * 0.51).abs() < 1e-4, "yaw {}", s.yaw_rad());
        assert!((s.v_ned_mps.x - 2.0).abs() < 1e-6);
        assert!((s.w_b_radps.z - 0.5).abs() < 1e-6);
    }

    #[test]
    fn state_at_extrapolates_a_little_and_refuses_more() {
        let delay = 0.015;
        let v = turning_tracker(delay);
        let (t_last, last) = v.latest().unwrap();
        let s = v.state_at(t_last + 0.05).unwrap();
        assert!((s.r_ned_m.x - (last.r_ned_m.x + 2.0 * 0.05)).abs() < 1e-5);
        assert!((s.yaw_rad() - (last.yaw_rad() + 0.5 * 0.05)).abs() < 1e-5);
        assert!(v.state_at(t_last + 0.2).is_none(), "beyond max_extrapolation_s");
        // The history keeps 2 s; the data spans 2 s, so 2.5 s before the end is gone.
        assert!(v.state_at(t_last - 2.5).is_none());
    }

    #[test]
    fn slerp_takes_the_short_way_across_plus_minus_pi() {
        let mut v = VehicleTracker::new(VehicleConfig::default());
        v.handle(T0, &pos(1000, 0.0, 0.0));
        v.handle(T0 + 0.02, &pos(1020, 0.0, 0.0));
        v.handle(T0, &att(1000, 3.1, 0.0));
        v.handle(T0 + 0.02, &att(1020, -3.1, 0.0));
        let off = v.clock().offset_s().unwrap();
        let s = v.state_at(off + 1.010).unwrap();
        assert!(s.yaw_rad().abs() > 3.1, "midway is ±π, got {}", s.yaw_rad());
    }

    #[test]
    fn quaternion_attitude_is_used_and_non_finite_is_dropped() {
        let mut v = VehicleTracker::new(VehicleConfig::default());
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, FRAC_PI_2);
        let msg = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: 500,
            q1: q.w as f32,
            q2: q.i as f32,
            q3: q.j as f32,
            q4: q.k as f32,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        });
        assert!(v.handle(T0, &msg));
        assert!(v.handle(T0, &pos(500, 1.0, 0.0)));
        assert!(!v.handle(T0, &att(520, f32::NAN, 0.0)));
        assert_eq!(v.counters().non_finite, 1);
        let (_, s) = v.latest().unwrap();
        assert!((s.yaw_rad() - FRAC_PI_2).abs() < 1e-6);
    }

    #[test]
    fn reboot_resets_the_history() {
        let mut v = turning_tracker(0.01);
        assert!(v.latest().is_some());
        // time_boot_ms restarts near zero.
        v.handle(T0 + 100.0, &att(100, 0.0, 0.0));
        assert_eq!(v.counters().clock_resets, 1);
        assert!(v.latest().is_none(), "no position since the reboot");
    }

    #[test]
    fn boot_clock_follows_a_companion_clock_step_both_ways() {
        // The companion wall clock steps +0.5 s (a backward step of the remote clock as seen
        // from here): provisional for 4 samples, re-anchored on the 5th; then −0.5 s: at once.
        let mut c = BootClock::default();
        for i in 0..100u32 {
            assert_eq!(c.observe(T0 + 10.0 + 0.02 * i as f64 + 0.01, 10_000 + 20 * i), (T0 + 10.0 + 0.02 * i as f64 + 0.01, false));
        }
        let resets: Vec<bool> = (100..105u32).map(|i| c.observe(T0 + 10.5 + 0.02 * i as f64 + 0.01, 10_000 + 20 * i).1).collect();
        assert_eq!(resets, [false, false, false, false, true]);
        assert!((c.offset_s().unwrap() - (T0 + 0.51)).abs() < 1e-6);
        assert!(c.observe(T0 + 10.0 + 0.02 * 105.0 + 0.01, 10_000 + 20 * 105).1);
        assert!((c.offset_s().unwrap() - (T0 + 0.01)).abs() < 1e-6);
        assert_eq!(c.map().steps(), 2);
    }

    #[test]
    fn timesync_replaces_the_offset_when_the_round_trip_is_short() {
        let mut c = BootClock::default();
        c.observe(T0 + 10.05, 10_000); // 50 ms transport delay
        assert!((c.offset_s().unwrap() - (T0 + 0.05)).abs() < 1e-9);
        // Request at T0+20.000, reply at T0+20.004, autopilot clock 20.002 s mid-way.
        assert!(c.timesync_sample(T0 + 20.0, T0 + 20.004, 20_002_000_000));
        assert!((c.offset_s().unwrap() - T0).abs() < 1e-6);
        assert!(!c.timesync_sample(T0 + 30.0, T0 + 30.5, 30_000_000_000), "slow round trip");
    }

    #[test]
    fn timesync_replies_to_our_requests_set_the_clock() {
        use crate::link::messages::timesync_request;
        let mut v = VehicleTracker::new(VehicleConfig::default());
        let MavMessage::TIMESYNC(req) = timesync_request(1_765_584_000_000_000) else { panic!() };
        assert_eq!((req.tc1, req.ts1), (0, 1_765_584_000_000_000_000));
        // The autopilot's own request is not a reply.
        assert!(!v.handle(T0, &MavMessage::TIMESYNC(mavlink::dialects::ardupilotmega::TIMESYNC_DATA { tc1: 0, ts1: 5 })));
        // Reply 2 ms later; autopilot boot clock at 100 s when it answered.
        let reply = mavlink::dialects::ardupilotmega::TIMESYNC_DATA { tc1: 100_000_000_000, ts1: req.ts1 };
        assert!(v.handle(T0 + 0.002, &MavMessage::TIMESYNC(reply)));
        assert!((v.clock().offset_s().unwrap() - (T0 + 0.001 - 100.0)).abs() < 1e-6);
    }

    #[test]
    fn stream_requests_cover_attitude_and_position() {
        let r = stream_requests(&StreamRates::default());
        assert_eq!(r, vec![(30, 20_000.0), (32, 20_000.0)]);
        assert_eq!(stream_request_messages(Target::autopilot(1), &StreamRates::default()).len(), 2);
    }
}
