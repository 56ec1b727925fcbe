//! Target trajectories: a start state and a list of timed segments, evaluated in closed form.
//!
//! Owns: the ground-truth motion of the target on the ground plane (north, east), its
//! velocity and heading at any time. Must never: draw random numbers or know about the
//! camera (the truth must not depend on what the vehicle does).
//!
//! Segments (each with `duration_s`), in a scenario's `[[target.segments]]`:
//! - `constant_velocity`: keep the current velocity.
//! - `constant_acceleration`: `accel_ne_mps2 = [a_n, a_e]` in world axes, or `along_mps2`
//!   along the heading at the segment's start (negative brakes).
//! - `turn`: `rate_dps` of heading change (positive clockwise seen from above, i.e. north
//!   towards east) at constant speed.
//! - `stop`: brake along the current velocity at `decel_mps2` (default 3) to standstill,
//!   then stand still for the rest of the segment.
//!
//! After the last segment the target keeps its final velocity. The heading follows the
//! velocity while the target moves faster than `HEADING_MIN_SPEED_MPS`, and is held otherwise.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};

/// Below this speed the heading is held rather than taken from the velocity.
pub const HEADING_MIN_SPEED_MPS: f64 = 0.05;

fn default_decel() -> f64 {
    3.0
}

/// One timed piece of a trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Segment {
    ConstantVelocity {
        duration_s: f64,
    },
    ConstantAcceleration {
        duration_s: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        accel_ne_mps2: Option<[f64; 2]>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        along_mps2: Option<f64>,
    },
    Turn {
        duration_s: f64,
        rate_dps: f64,
    },
    Stop {
        duration_s: f64,
        #[serde(default = "default_decel")]
        decel_mps2: f64,
    },
}

impl Segment {
    pub fn duration_s(&self) -> f64 {
        match *self {
            Segment::ConstantVelocity { duration_s }
            | Segment::ConstantAcceleration { duration_s, .. }
            | Segment::Turn { duration_s, .. }
            | Segment::Stop { duration_s, .. } => duration_s,
        }
    }
}

impl Validate for Segment {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "duration_s", self.duration_s()));
        errors.check(self.check_motion(key));
    }
}

impl Segment {
    /// The motion's own numbers (one problem at most: the kinds are exclusive).
    fn check_motion(&self, key: &str) -> Result<(), ConfigError> {
        match *self {
            Segment::ConstantVelocity { .. } => Ok(()),
            Segment::ConstantAcceleration { accel_ne_mps2, along_mps2, .. } => match (accel_ne_mps2, along_mps2) {
                (Some(a), None) => {
                    ConfigError::finite(key, "accel_ne_mps2[0]", a[0])?;
                    ConfigError::finite(key, "accel_ne_mps2[1]", a[1])
                }
                (None, Some(a)) => ConfigError::finite(key, "along_mps2", a),
                _ => Err(ConfigError::new(
                    ConfigError::key(key, "accel_ne_mps2"),
                    "give exactly one of `accel_ne_mps2` (world axes) or `along_mps2` (along the heading)",
                )),
            },
            Segment::Turn { rate_dps, .. } => ConfigError::finite(key, "rate_dps", rate_dps),
            Segment::Stop { decel_mps2, .. } => ConfigError::positive(key, "decel_mps2", decel_mps2),
        }
    }
}

/// The target's ground-truth state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetState {
    /// Ground point under the target's centre, (north, east) in m.
    pub r_ne_m: Vector2<f64>,
    /// Velocity (north, east) in m/s.
    pub v_ne_mps: Vector2<f64>,
    /// Heading (rad, from north towards east).
    pub heading_rad: f64,
}

#[derive(Debug, Clone, Copy)]
enum Motion {
    /// Constant acceleration (zero for constant velocity).
    Accel(Vector2<f64>),
    /// Constant-speed turn at `rate` rad/s.
    Turn(f64),
    /// Braking at `decel` along `dir` for `t_brake` s, then standstill.
    Stop { dir: Vector2<f64>, decel: f64, t_brake: f64 },
}

#[derive(Debug, Clone, Copy)]
struct Piece {
    t0_s: f64,
    start: TargetState,
    motion: Motion,
}

/// A trajectory ready to evaluate.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pieces: Vec<Piece>,
    end_s: f64,
    end: TargetState,
}

fn heading_of(v: &Vector2<f64>, held: f64) -> f64 {
    if v.norm() > HEADING_MIN_SPEED_MPS {
        v.y.atan2(v.x)
    } else {
        held
    }
}

fn unit(heading_rad: f64) -> Vector2<f64> {
    Vector2::new(heading_rad.cos(), heading_rad.sin())
}

impl Piece {
    fn eval(&self, t_s: f64) -> TargetState {
        let tau = (t_s - self.t0_s).max(0.0);
        let s = &self.start;
        match self.motion {
            Motion::Accel(a) => {
                let v = s.v_ne_mps + a * tau;
                TargetState { r_ne_m: s.r_ne_m + s.v_ne_mps * tau + 0.5 * a * tau * tau, v_ne_mps: v, heading_rad: heading_of(&v, s.heading_rad) }
            }
            Motion::Turn(rate) => {
                let speed = s.v_ne_mps.norm();
                // The direction of travel turns; a (near) standing target turns in place.
                let th0 = if speed > HEADING_MIN_SPEED_MPS { s.v_ne_mps.y.atan2(s.v_ne_mps.x) } else { s.heading_rad };
                let th = th0 + rate * tau;
                let dr = if rate.abs() < 1e-9 {
                    s.v_ne_mps * tau
                } else {
                    (speed / rate) * Vector2::new(th.sin() - th0.sin(), th0.cos() - th.cos())
                };
                let heading = if speed > HEADING_MIN_SPEED_MPS { th } else { s.heading_rad + rate * tau };
                TargetState { r_ne_m: s.r_ne_m + dr, v_ne_mps: speed * unit(th), heading_rad: heading }
            }
            Motion::Stop { dir, decel, t_brake } => {
                let tb = tau.min(t_brake);
                let speed0 = s.v_ne_mps.norm();
                let v = dir * (speed0 - decel * tb);
                let r = s.r_ne_m + dir * (speed0 * tb - 0.5 * decel * tb * tb);
                let v = if tau >= t_brake { Vector2::zeros() } else { v };
                TargetState { r_ne_m: r, v_ne_mps: v, heading_rad: s.heading_rad }
            }
        }
    }
}

impl Trajectory {
    /// Builds the trajectory; `key` names the segment list for errors.
    pub fn new(start: TargetState, segments: &[Segment], key: &str) -> Result<Self, ConfigError> {
        let mut pieces = Vec::with_capacity(segments.len());
        let mut t0 = 0.0;
        let mut state = start;
        for (i, seg) in segments.iter().enumerate() {
            let seg_key = format!("{key}[{i}]");
            seg.validate(&seg_key)?;
            let motion = match *seg {
                Segment::ConstantVelocity { .. } => Motion::Accel(Vector2::zeros()),
                Segment::ConstantAcceleration { accel_ne_mps2: Some(a), .. } => Motion::Accel(Vector2::new(a[0], a[1])),
                Segment::ConstantAcceleration { along_mps2, .. } => Motion::Accel(unit(state.heading_rad) * along_mps2.unwrap_or(0.0)),
                Segment::Turn { rate_dps, .. } => Motion::Turn(rate_dps.to_radians()),
                Segment::Stop { decel_mps2, duration_s } => {
                    let speed = state.v_ne_mps.norm();
                    let t_brake = speed / decel_mps2;
                    if t_brake > duration_s {
                        return Err(ConfigError::new(
                            format!("{seg_key}.decel_mps2"),
                            format!("braking from {speed:.2} m/s at {decel_mps2} m/s² takes {t_brake:.2} s, longer than the segment's {duration_s} s"),
                        ));
                    }
                    let dir = if speed > 0.0 { state.v_ne_mps / speed } else { unit(state.heading_rad) };
                    Motion::Stop { dir, decel: decel_mps2, t_brake }
                }
            };
            let piece = Piece { t0_s: t0, start: state, motion };
            t0 += seg.duration_s();
            state = piece.eval(t0);
            pieces.push(piece);
        }
        Ok(Self { pieces, end_s: t0, end: state })
    }

    /// The state at `t_s` (before 0: the start; after the last segment: constant velocity).
    pub fn state_at(&self, t_s: f64) -> TargetState {
        if t_s >= self.end_s {
            let tau = t_s - self.end_s;
            return TargetState { r_ne_m: self.end.r_ne_m + self.end.v_ne_mps * tau, ..self.end };
        }
        let i = self.pieces.partition_point(|p| p.t0_s <= t_s).saturating_sub(1);
        self.pieces[i].eval(t_s)
    }

    /// Time at which the last segment ends (s).
    pub fn end_s(&self) -> f64 {
        self.end_s
    }

    /// The highest speed reached up to `until_s` (m/s). Exact: the speed is convex within a
    /// constant-acceleration piece and constant or falling in the others, so the maximum is
    /// at a piece boundary.
    pub fn max_speed_mps(&self, until_s: f64) -> f64 {
        let mut times: Vec<f64> = self.pieces.iter().map(|p| p.t0_s).filter(|&t| t < until_s).collect();
        times.push(until_s.min(self.end_s));
        times.push(until_s);
        times.into_iter().map(|t| self.state_at(t).v_ne_mps.norm()).fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start(speed: f64, heading_deg: f64) -> TargetState {
        let h = heading_deg.to_radians();
        TargetState { r_ne_m: Vector2::zeros(), v_ne_mps: speed * unit(h), heading_rad: h }
    }

    /// Position must be the integral of velocity: check by finite differences everywhere.
    #[test]
    fn velocity_is_the_derivative_of_position() {
        let segs = vec![
            Segment::ConstantAcceleration { duration_s: 3.0, accel_ne_mps2: None, along_mps2: Some(0.5) },
            Segment::Turn { duration_s: 5.0, rate_dps: 20.0 },
            Segment::ConstantAcceleration { duration_s: 2.0, accel_ne_mps2: Some([0.2, -0.3]), along_mps2: None },
            Segment::Stop { duration_s: 4.0, decel_mps2: 2.0 },
            Segment::ConstantVelocity { duration_s: 1.0 },
        ];
        let tr = Trajectory::new(start(1.0, 90.0), &segs, "target.segments").unwrap();
        let h = 1e-5;
        let mut t = 0.01;
        while t < 16.0 {
            let d = (tr.state_at(t + h).r_ne_m - tr.state_at(t - h).r_ne_m) / (2.0 * h);
            let v = tr.state_at(t).v_ne_mps;
            assert!((d - v).norm() < 1e-4, "t={t}: dr/dt {d:?} vs v {v:?}");
            t += 0.0731;
        }
        // Position is continuous across the boundaries.
        for b in [3.0, 8.0, 10.0, 14.0] {
            assert!((tr.state_at(b - 1e-9).r_ne_m - tr.state_at(b + 1e-9).r_ne_m).norm() < 1e-6);
        }
    }

    #[test]
    fn turn_changes_heading_at_the_rate_and_keeps_speed() {
        let tr = Trajectory::new(start(2.0, 0.0), &[Segment::Turn { duration_s: 9.0, rate_dps: 10.0 }], "s").unwrap();
        let s = tr.state_at(4.5);
        assert!((s.heading_rad - 45f64.to_radians()).abs() < 1e-12);
        assert!((s.v_ne_mps.norm() - 2.0).abs() < 1e-12);
        // A quarter circle of radius v/ω ends at (R, R) from a northbound start turning east.
        let r = 2.0 / 10f64.to_radians();
        let e = tr.state_at(9.0);
        assert!((e.r_ne_m - Vector2::new(r, r)).norm() < 1e-9, "{:?}", e.r_ne_m);
    }

    #[test]
    fn stop_brakes_then_stands_and_holds_heading() {
        let tr = Trajectory::new(start(3.0, 90.0), &[Segment::Stop { duration_s: 5.0, decel_mps2: 3.0 }], "s").unwrap();
        let s = tr.state_at(4.0);
        assert_eq!(s.v_ne_mps, Vector2::zeros());
        assert!((s.r_ne_m - Vector2::new(0.0, 1.5)).norm() < 1e-12);
        assert!((s.heading_rad - 90f64.to_radians()).abs() < 1e-12);
        let err = Trajectory::new(start(3.0, 0.0), &[Segment::Stop { duration_s: 0.5, decel_mps2: 3.0 }], "target.segments")
            .unwrap_err();
        assert_eq!(err.key, "target.segments[0].decel_mps2");
    }

    #[test]
    fn bad_segments_name_their_key() {
        let bad = [Segment::ConstantVelocity { duration_s: 1.0 }, Segment::Turn { duration_s: -1.0, rate_dps: 1.0 }];
        assert_eq!(Trajectory::new(start(0.0, 0.0), &bad, "target.segments").unwrap_err().key, "target.segments[1].duration_s");
        let both = [Segment::ConstantAcceleration { duration_s: 1.0, accel_ne_mps2: Some([1.0, 0.0]), along_mps2: Some(1.0) }];
        assert_eq!(Trajectory::new(start(0.0, 0.0), &both, "t").unwrap_err().key, "t[0].accel_ne_mps2");
    }

    #[test]
    fn max_speed_sees_the_peak_and_constant_velocity_after_the_end() {
        let segs = [
            Segment::ConstantAcceleration { duration_s: 2.0, accel_ne_mps2: None, along_mps2: Some(1.0) },
            Segment::ConstantAcceleration { duration_s: 1.0, accel_ne_mps2: None, along_mps2: Some(-1.0) },
        ];
        let tr = Trajectory::new(start(1.0, 0.0), &segs, "s").unwrap();
        assert!((tr.max_speed_mps(10.0) - 3.0).abs() < 1e-12);
        let a = tr.state_at(5.0);
        let b = tr.state_at(6.0);
        assert!(((b.r_ne_m - a.r_ne_m) - a.v_ne_mps).norm() < 1e-12);
    }
}
