//! The safety envelope: every setpoint passes through it before it leaves.
//!
//! Owns: speed, vertical-speed, yaw-rate and acceleration (slew) limits, the altitude floor
//! and ceiling, the horizontal geofence around home, and the last setpoint sent (the only
//! state, for the slew). Must never: return a non-finite setpoint, whatever it is given.
//!
//! # Order of the limits (`Envelope::limit`)
//! 1. speed limits on the wanted setpoint (horizontal speed scaled, keeping the direction;
//!    climb and descent separately; yaw rate);
//! 2. slew from the last output (or, on the first call, from the vehicle's velocity): at most
//!    `max_accel_mps2 · dt` of velocity change (3-D) and `max_yaw_accel_radps2 · dt` of yaw
//!    rate;
//! 3. the boundaries, which win over the slew: the speed towards the floor, the ceiling and
//!    the fence is at most `min(k·m, sqrt(2·a_max·m))` at a margin `m` (a braking curve
//!    consistent with the slew, so in normal flight step 3 does not fight step 2), and beyond
//!    a boundary the command moves away from it at `k·excess`. Below the floor no descent is
//!    ever commanded; beyond the fence only the inward radial component remains (tangential
//!    motion is kept);
//! 4. the speed limits again (the push back from a boundary is bounded too).
//!
//! A non-finite input (setpoint, vehicle state, home, dt) or a negative dt gives the zero
//! hold: slewed from the last output when there is one and `dt` is usable, else zero at once.

use nalgebra::Vector3;

use crate::config::{ConfigError, Validate};
use crate::controller::config::EnvelopeConfig;
use crate::controller::Setpoint;
use crate::geometry::VehicleState;

/// Which limits acted on a setpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LimitFlags {
    pub horizontal_speed: bool,
    pub vertical_speed: bool,
    pub yaw_rate: bool,
    pub accel: bool,
    pub yaw_accel: bool,
    pub min_altitude: bool,
    pub max_altitude: bool,
    pub geofence: bool,
    /// An input was not finite (or dt negative): the output is the hold.
    pub non_finite_input: bool,
    /// The output is the zero-velocity hold (asked for, or forced by a bad input).
    pub hold: bool,
}

impl LimitFlags {
    /// Whether any limit changed the setpoint (or the hold was forced).
    pub fn any(&self) -> bool {
        self.horizontal_speed
            || self.vertical_speed
            || self.yaw_rate
            || self.accel
            || self.yaw_accel
            || self.min_altitude
            || self.max_altitude
            || self.geofence
            || self.non_finite_input
    }
}

/// What the floor does below it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Climb {
    /// Push back up above the floor (a tracking setpoint in flight).
    BackAboveFloor,
    /// Only refuse to descend (every hold: engaging on the ground must not take off).
    Never,
}

/// The setpoint to send and which limits acted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limited {
    pub setpoint: Setpoint,
    pub flags: LimitFlags,
}

/// The envelope. Its only state is the last setpoint it returned.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    cfg: EnvelopeConfig,
    last: Option<Setpoint>,
}

/// Changes smaller than this are not reported as a limit acting.
const ACTED_EPS: f64 = 1e-12;

impl Envelope {
    pub fn new(cfg: EnvelopeConfig) -> Result<Self, ConfigError> {
        cfg.validate("envelope")?;
        Ok(Self { cfg, last: None })
    }

    pub fn config(&self) -> &EnvelopeConfig {
        &self.cfg
    }

    /// The last setpoint returned, if any.
    pub fn last(&self) -> Option<Setpoint> {
        self.last
    }

    /// Forgets the last setpoint: the next call slews from the vehicle's own velocity.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Limits `wanted` for a vehicle in state `vehicle`, `dt_s` after the previous call
    /// (module doc). `home_ned_m` is the origin of the altitude and the geofence.
    pub fn limit(&mut self, wanted: Setpoint, vehicle: &VehicleState, home_ned_m: Vector3<f64>, dt_s: f64) -> Limited {
        self.limit_with(wanted, vehicle, home_ned_m, dt_s, Climb::BackAboveFloor)
    }

    fn limit_with(&mut self, wanted: Setpoint, vehicle: &VehicleState, home_ned_m: Vector3<f64>, dt_s: f64, climb: Climb) -> Limited {
        let dt_ok = dt_s.is_finite() && dt_s >= 0.0;
        let inputs_ok = wanted.is_finite() && vehicle.is_finite() && home_ned_m.iter().all(|v| v.is_finite());
        let out = if dt_ok && inputs_ok {
            self.limit_valid(wanted, vehicle, &home_ned_m, dt_s.min(self.cfg.max_dt_s), climb)
        } else {
            self.forced_hold(dt_ok.then(|| dt_s.min(self.cfg.max_dt_s)))
        };
        // Belt and braces: nothing non-finite leaves, whatever happened above.
        let out = if out.setpoint.is_finite() {
            out
        } else {
            Limited { setpoint: Setpoint::HOLD, flags: LimitFlags { non_finite_input: true, hold: true, ..out.flags } }
        };
        self.last = Some(out.setpoint);
        out
    }

    /// The zero-velocity hold (the runtime's lost state), through the same limits: slewed,
    /// and moving back inside the fence if the vehicle is out. The hold never climbs: below the floor it only refuses to descend (a vehicle engaged
    /// on the ground stays there), while beyond the fence it still moves back inside.
    pub fn hold(&mut self, vehicle: &VehicleState, home_ned_m: Vector3<f64>, dt_s: f64) -> Limited {
        let mut out = self.limit_with(Setpoint::HOLD, vehicle, home_ned_m, dt_s, Climb::Never);
        out.flags.hold = true;
        out
    }

    /// The zero-velocity hold when the vehicle's state is not known (a stale pose): slewed
    /// from the last output, with no boundary logic (it would judge a position that is not
    /// the vehicle's).
    pub fn hold_blind(&mut self, dt_s: f64) -> Limited {
        let dt = (dt_s.is_finite() && dt_s >= 0.0).then(|| dt_s.min(self.cfg.max_dt_s));
        let mut out = self.forced_hold(dt);
        out.flags.non_finite_input = false;
        self.last = Some(out.setpoint);
        out
    }

    fn limit_valid(&self, wanted: Setpoint, vehicle: &VehicleState, home_ned_m: &Vector3<f64>, dt_s: f64, climb: Climb) -> Limited {
        let mut flags = LimitFlags::default();
        let sp = self.speed_limits(wanted, &mut flags);
        let from = self.last.unwrap_or(Setpoint {
            v_ned_mps: vehicle.v_ned_mps,
            yaw_rate_radps: vehicle.yaw_rate_radps(),
        });
        let sp = self.slew(from, sp, dt_s, &mut flags);
        let sp = self.boundaries(sp, vehicle, home_ned_m, climb, &mut flags);
        let sp = self.speed_limits(sp, &mut flags);
        Limited { setpoint: sp, flags }
    }

    /// The hold forced by a bad input: slewed from the last output if `dt_s` is usable.
    fn forced_hold(&self, dt_s: Option<f64>) -> Limited {
        let mut flags = LimitFlags { non_finite_input: true, hold: true, ..LimitFlags::default() };
        let setpoint = match (self.last, dt_s) {
            (Some(last), Some(dt)) if last.is_finite() => self.slew(last, Setpoint::HOLD, dt, &mut flags),
            _ => Setpoint::HOLD,
        };
        Limited { setpoint, flags }
    }

    fn speed_limits(&self, sp: Setpoint, flags: &mut LimitFlags) -> Setpoint {
        let c = &self.cfg;
        let v = sp.v_ned_mps;
        let h = v.x.hypot(v.y);
        let scale = if h > c.max_horizontal_speed_mps { c.max_horizontal_speed_mps / h } else { 1.0 };
        flags.horizontal_speed |= scale < 1.0;
        let v_d = v.z.clamp(-c.max_climb_speed_mps, c.max_descent_speed_mps);
        flags.vertical_speed |= v_d != v.z;
        let yaw = sp.yaw_rate_radps.clamp(-c.max_yaw_rate_radps, c.max_yaw_rate_radps);
        flags.yaw_rate |= yaw != sp.yaw_rate_radps;
        Setpoint { v_ned_mps: Vector3::new(v.x * scale, v.y * scale, v_d), yaw_rate_radps: yaw }
    }

    fn slew(&self, from: Setpoint, to: Setpoint, dt_s: f64, flags: &mut LimitFlags) -> Setpoint {
        let (v, v_acted) = slew_vec(&from.v_ned_mps, &to.v_ned_mps, self.cfg.max_accel_mps2 * dt_s);
        let (w, w_acted) = slew_vec(
            &Vector3::new(from.yaw_rate_radps, 0.0, 0.0),
            &Vector3::new(to.yaw_rate_radps, 0.0, 0.0),
            self.cfg.max_yaw_accel_radps2 * dt_s,
        );
        flags.accel |= v_acted;
        flags.yaw_accel |= w_acted;
        Setpoint { v_ned_mps: v, yaw_rate_radps: w.x }
    }

    fn boundaries(&self, sp: Setpoint, vehicle: &VehicleState, home_ned_m: &Vector3<f64>, climb: Climb, flags: &mut LimitFlags) -> Setpoint {
        let c = &self.cfg;
        let toward = |margin_m: f64| toward_boundary_limit_mps(margin_m, c.boundary_gain_per_s, c.max_accel_mps2);
        let mut v = sp.v_ned_mps;

        // Altitude above home; down is +z in NED.
        let alt_m = home_ned_m.z - vehicle.r_ned_m.z;
        let max_down = match climb {
            Climb::BackAboveFloor => toward(alt_m - c.min_altitude_m),
            Climb::Never => toward(alt_m - c.min_altitude_m).max(0.0),
        };
        if v.z > max_down + ACTED_EPS {
            v.z = max_down;
            flags.min_altitude = true;
        }
        let max_up = toward(c.max_altitude_m - alt_m);
        if -v.z > max_up + ACTED_EPS {
            v.z = -max_up;
            flags.max_altitude = true;
        }

        // Horizontal distance from home: limit the outward radial component only.
        let offset = Vector3::new(vehicle.r_ned_m.x - home_ned_m.x, vehicle.r_ned_m.y - home_ned_m.y, 0.0);
        let dist_m = offset.norm();
        if dist_m > 1e-9 {
            let r_hat = offset / dist_m;
            let v_out = v.dot(&r_hat);
            let max_out = toward(c.max_distance_from_home_m - dist_m);
            if v_out > max_out + ACTED_EPS {
                v += (max_out - v_out) * r_hat;
                flags.geofence = true;
            }
        }
        Setpoint { v_ned_mps: v, ..sp }
    }
}

/// Moves `from` towards `to` by at most `max_step` (Euclidean). Returns the result and
/// whether the step was limited.
fn slew_vec(from: &Vector3<f64>, to: &Vector3<f64>, max_step: f64) -> (Vector3<f64>, bool) {
    let d = to - from;
    let n = d.norm();
    if n > max_step + ACTED_EPS {
        (from + d * (max_step / n), true)
    } else {
        (*to, false)
    }
}

/// The largest speed (m/s) allowed towards a boundary `margin_m` away: a braking curve
/// `min(k·m, sqrt(2·a·m))` inside, `k·m` (negative: move away) beyond it.
fn toward_boundary_limit_mps(margin_m: f64, gain_per_s: f64, accel_mps2: f64) -> f64 {
    if margin_m <= 0.0 {
        gain_per_s * margin_m
    } else {
        (gain_per_s * margin_m).min((2.0 * accel_mps2 * margin_m).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    const DT: f64 = 0.02;

    fn vehicle_at(r_ned_m: Vector3<f64>) -> VehicleState {
        VehicleState { r_ned_m, v_ned_mps: Vector3::zeros(), q_nb: UnitQuaternion::identity(), w_b_radps: Vector3::zeros() }
    }
    /// 10 m up, at home.
    fn hover() -> VehicleState {
        vehicle_at(Vector3::new(0.0, 0.0, -10.0))
    }
    fn sp(n: f64, e: f64, d: f64, yaw: f64) -> Setpoint {
        Setpoint { v_ned_mps: Vector3::new(n, e, d), yaw_rate_radps: yaw }
    }
    /// An envelope whose slew never binds, to test the other limits on their own.
    fn no_slew(cfg: EnvelopeConfig) -> Envelope {
        Envelope::new(EnvelopeConfig { max_accel_mps2: 1e6, max_yaw_accel_radps2: 1e6, ..cfg }).unwrap()
    }
    fn home() -> Vector3<f64> {
        Vector3::zeros()
    }

    #[test]
    fn inside_all_limits_passes_unchanged() {
        let mut env = no_slew(EnvelopeConfig::default());
        let want = sp(1.0, -2.0, 0.5, 0.3);
        let out = env.limit(want, &hover(), home(), DT);
        assert_eq!(out.setpoint, want);
        assert!(!out.flags.any(), "{:?}", out.flags);
    }

    #[test]
    fn horizontal_speed_is_scaled_keeping_direction() {
        let cfg = EnvelopeConfig::default();
        let mut env = no_slew(cfg);
        let out = env.limit(sp(30.0, 40.0, 0.0, 0.0), &hover(), home(), DT);
        let v = out.setpoint.v_ned_mps;
        assert!((v.x.hypot(v.y) - cfg.max_horizontal_speed_mps).abs() < 1e-12);
        assert!((v.y / v.x - 40.0 / 30.0).abs() < 1e-12);
        assert_eq!(out.flags, LimitFlags { horizontal_speed: true, ..Default::default() });
    }

    #[test]
    fn climb_and_descent_are_limited_separately() {
        let cfg = EnvelopeConfig::default();
        let mut env = no_slew(cfg);
        let up = env.limit(sp(0.0, 0.0, -10.0, 0.0), &hover(), home(), DT);
        assert_eq!(up.setpoint.v_ned_mps.z, -cfg.max_climb_speed_mps);
        assert_eq!(up.flags, LimitFlags { vertical_speed: true, ..Default::default() });
        let down = env.limit(sp(0.0, 0.0, 10.0, 0.0), &hover(), home(), DT);
        assert_eq!(down.setpoint.v_ned_mps.z, cfg.max_descent_speed_mps);
        assert!(down.flags.vertical_speed);
    }

    #[test]
    fn yaw_rate_is_limited() {
        let cfg = EnvelopeConfig::default();
        let mut env = no_slew(cfg);
        let out = env.limit(sp(0.0, 0.0, 0.0, -5.0), &hover(), home(), DT);
        assert_eq!(out.setpoint.yaw_rate_radps, -cfg.max_yaw_rate_radps);
        assert_eq!(out.flags, LimitFlags { yaw_rate: true, ..Default::default() });
    }

    #[test]
    fn slew_limits_the_change_per_step_over_several_steps() {
        let cfg = EnvelopeConfig::default();
        let mut env = Envelope::new(cfg).unwrap();
        let want = sp(6.0, 0.0, 0.0, 1.0);
        let step = cfg.max_accel_mps2 * DT;
        let yaw_step = cfg.max_yaw_accel_radps2 * DT;
        // The first call slews from the vehicle's velocity (zero here).
        let mut prev = Setpoint::HOLD;
        let mut n = 0;
        loop {
            let out = env.limit(want, &hover(), home(), DT);
            let dv = (out.setpoint.v_ned_mps - prev.v_ned_mps).norm();
            assert!(dv <= step + 1e-12, "step {n}: Δv {dv}");
            assert!((out.setpoint.yaw_rate_radps - prev.yaw_rate_radps).abs() <= yaw_step + 1e-12);
            prev = out.setpoint;
            n += 1;
            if out.setpoint == want {
                assert!(!out.flags.accel);
                break;
            }
            assert!(out.flags.accel || out.flags.yaw_accel);
            assert!(n < 1000);
        }
        // 6 m/s at 3 m/s² takes 2 s: 100 steps of 20 ms (rounding may add one).
        let expect = (6.0 / step).ceil() as i32;
        assert!((n - expect).abs() <= 1, "{n} steps, expected {expect}");
    }

    #[test]
    fn zero_dt_repeats_and_long_dt_is_capped() {
        let cfg = EnvelopeConfig::default();
        let mut env = Envelope::new(cfg).unwrap();
        let first = env.limit(sp(1.0, 0.0, 0.0, 0.0), &hover(), home(), DT).setpoint;
        let again = env.limit(sp(5.0, 0.0, 0.0, 0.0), &hover(), home(), 0.0);
        assert_eq!(again.setpoint, first);
        assert!(again.flags.accel && !again.flags.non_finite_input);
        // A 10 s gap allows only max_dt_s worth of change.
        let gap = env.limit(sp(8.0, 0.0, 0.0, 0.0), &hover(), home(), 10.0);
        let dv = gap.setpoint.v_ned_mps.x - first.v_ned_mps.x;
        assert!((dv - cfg.max_accel_mps2 * cfg.max_dt_s).abs() < 1e-12, "{dv}");
    }

    #[test]
    fn first_call_slews_from_the_vehicle_velocity() {
        let cfg = EnvelopeConfig::default();
        let mut env = Envelope::new(cfg).unwrap();
        let mut moving = hover();
        moving.v_ned_mps = Vector3::new(5.0, 0.0, 0.0);
        let out = env.limit(Setpoint::HOLD, &moving, home(), DT);
        assert!((out.setpoint.v_ned_mps.x - (5.0 - cfg.max_accel_mps2 * DT)).abs() < 1e-12);
    }

    #[test]
    fn non_finite_inputs_give_a_finite_hold() {
        let bad_sp = [
            sp(f64::NAN, 0.0, 0.0, 0.0),
            sp(0.0, f64::INFINITY, 0.0, 0.0),
            sp(0.0, 0.0, 0.0, f64::NEG_INFINITY),
        ];
        let mut bad_vehicle = hover();
        bad_vehicle.q_nb = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        let cruise = sp(4.0, 0.0, 0.0, 0.5);
        let fresh_at_cruise = || {
            let mut env = no_slew(EnvelopeConfig::default());
            env.limit(cruise, &hover(), home(), DT);
            Envelope { cfg: EnvelopeConfig::default(), ..env }
        };
        // Bad setpoint or vehicle with a good last output: slewed towards zero.
        for (want, veh) in bad_sp.iter().map(|s| (*s, hover())).chain([(cruise, bad_vehicle)]) {
            let mut env = fresh_at_cruise();
            let out = env.limit(want, &veh, home(), DT);
            assert!(out.setpoint.is_finite());
            assert!(out.flags.non_finite_input && out.flags.hold);
            let v = out.setpoint.v_ned_mps.x;
            assert!(v < 4.0 && v > 0.0, "not slewed towards zero: {v}");
        }
        // Bad dt: zero at once. Bad home too.
        for dt in [f64::NAN, f64::INFINITY, -0.1] {
            let mut env = fresh_at_cruise();
            let out = env.limit(cruise, &hover(), home(), dt);
            assert_eq!(out.setpoint, Setpoint::HOLD, "dt {dt}");
            assert!(out.flags.non_finite_input);
        }
        let mut env = fresh_at_cruise();
        let out = env.limit(cruise, &hover(), Vector3::new(f64::NAN, 0.0, 0.0), DT);
        assert!(out.setpoint.is_finite() && out.flags.non_finite_input);
        // No last output: zero at once.
        let mut env = Envelope::new(EnvelopeConfig::default()).unwrap();
        let out = env.limit(bad_sp[0], &hover(), home(), DT);
        assert_eq!(out.setpoint, Setpoint::HOLD);
        // Recovery: a good input afterwards is followed again.
        let out = env.limit(sp(0.01, 0.0, 0.0, 0.0), &hover(), home(), DT);
        assert!(!out.flags.non_finite_input && out.setpoint.v_ned_mps.x == 0.01);
    }

    #[test]
    fn min_altitude_no_descent_below_and_climb_back() {
        let cfg = EnvelopeConfig { min_altitude_m: 2.0, ..EnvelopeConfig::default() };
        let mut env = no_slew(cfg);
        let descend = sp(1.0, 0.0, 1.0, 0.0);
        // Well above: descent allowed.
        assert_eq!(env.limit(descend, &vehicle_at(Vector3::new(0.0, 0.0, -10.0)), home(), DT).setpoint, descend);
        // Exactly at the floor: no descent.
        let at = env.limit(descend, &vehicle_at(Vector3::new(0.0, 0.0, -2.0)), home(), DT);
        assert!(at.setpoint.v_ned_mps.z <= 0.0 && at.flags.min_altitude);
        assert_eq!(at.setpoint.v_ned_mps.x, 1.0, "horizontal motion untouched");
        // Below: a tracking command climbs back (negative down)...
        let below = env.limit(descend, &vehicle_at(Vector3::new(0.0, 0.0, -1.0)), home(), DT);
        assert!(below.setpoint.v_ned_mps.z < 0.0 && below.flags.min_altitude);
        // ...but the hold never climbs: on the ground (or below the floor) it stays put.
        for alt_m in [0.0, 1.0] {
            let held = env.hold(&vehicle_at(Vector3::new(0.0, 0.0, -alt_m)), home(), DT);
            assert_eq!(held.setpoint.v_ned_mps.z, 0.0, "hold at {alt_m} m must not climb");
            assert!(held.flags.hold);
        }
        // Just above: descent slowed on the braking curve.
        let near = env.limit(descend, &vehicle_at(Vector3::new(0.0, 0.0, -2.2)), home(), DT);
        assert!(near.setpoint.v_ned_mps.z > 0.0 && near.setpoint.v_ned_mps.z < 1.0);
        // Altitude is relative to home.
        let high_home = Vector3::new(0.0, 0.0, -50.0);
        let out = env.limit(descend, &vehicle_at(Vector3::new(0.0, 0.0, -51.0)), high_home, DT);
        assert!(out.setpoint.v_ned_mps.z < 0.0);
    }

    #[test]
    fn geofence_allows_only_inward_motion_beyond_it() {
        let cfg = EnvelopeConfig { max_distance_from_home_m: 50.0, ..EnvelopeConfig::default() };
        let mut env = no_slew(cfg);
        let out_north = sp(3.0, 2.0, 0.0, 0.0);
        // Inside, far from the fence: untouched.
        let r = env.limit(out_north, &vehicle_at(Vector3::new(10.0, 0.0, -10.0)), home(), DT);
        assert_eq!(r.setpoint, out_north);
        // On the fence: the outward (north) component is removed, tangential (east) kept.
        let r = env.limit(out_north, &vehicle_at(Vector3::new(50.0, 0.0, -10.0)), home(), DT);
        assert!(r.setpoint.v_ned_mps.x.abs() < 1e-12 && r.setpoint.v_ned_mps.y == 2.0 && r.flags.geofence);
        // 1 m beyond it: moves inward (at k·1 m) even when asked to hold; commands more
        // inward than that pass.
        let beyond = vehicle_at(Vector3::new(0.0, -51.0, -10.0));
        let r = env.hold(&beyond, home(), DT);
        assert!((r.setpoint.v_ned_mps.y - cfg.boundary_gain_per_s * 1.0).abs() < 1e-9 && r.flags.geofence);
        let inward = sp(0.0, 3.0, 0.0, 0.0);
        assert_eq!(env.limit(inward, &beyond, home(), DT).setpoint, inward);
        // Fence is around home, not the origin.
        let r = env.limit(out_north, &vehicle_at(Vector3::new(60.0, 0.0, -10.0)), Vector3::new(20.0, 0.0, 0.0), DT);
        assert!(!r.flags.geofence);
    }

    #[test]
    fn approaching_the_fence_stops_at_it() {
        // Fly outward at full speed with the real slew; the vehicle follows the setpoint
        // exactly. It must stop at the fence, not coast through.
        let cfg = EnvelopeConfig { max_distance_from_home_m: 30.0, ..EnvelopeConfig::default() };
        let mut env = Envelope::new(cfg).unwrap();
        let mut veh = hover();
        let mut max_n: f64 = 0.0;
        for _ in 0..3000 {
            let out = env.limit(sp(20.0, 0.0, 0.0, 0.0), &veh, home(), DT);
            veh.v_ned_mps = out.setpoint.v_ned_mps;
            veh.r_ned_m += out.setpoint.v_ned_mps * DT;
            max_n = max_n.max(veh.r_ned_m.x);
        }
        assert!(max_n <= 30.0 + 0.05, "overshoot to {max_n}");
        assert!(max_n > 29.0, "stopped short at {max_n}");
    }
}
