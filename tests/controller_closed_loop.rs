#![allow(non_snake_case)]
//! Closed-loop kinematic tests of the controller: a target moving straight, a point-mass
//! camera whose velocity follows the (enveloped) setpoint with a first-order lag and whose
//! yaw integrates the commanded yaw rate, the controller fed the TRUE state as an
//! `Estimate`. Checks that the viewing angle ψ converges to ψ_exp from ±20° offsets (and
//! that with the angle law's sign reversed it does not), the distance to d_exp, and that
//! the target stays centred.

use boxtrack::controller::{ControllerConfig, Envelope, EnvelopeConfig, Ibvs, VehicleLimits};
use boxtrack::estimator::{idx, Estimate, StateCovariance, StateVector};
use boxtrack::geometry::{rot_z, wrap_pi, CameraMount, Frame, VehicleState, R_nv};
use nalgebra::{UnitQuaternion, Vector3};

const DT_S: f64 = 0.02;
/// Velocity response time constant of the point-mass vehicle (s).
const TAU_S: f64 = 0.3;
/// Height of the target's reference point above the ground (m); the camera holds x2 = 0,
/// i.e. converges to this height.
const TARGET_HEIGHT_M: f64 = 1.0;

struct Case {
    speed_mps: f64,
    heading_rad: f64,
    /// Initial ψ − ψ_exp (rad).
    psi_offset_rad: f64,
    /// Initial horizontal distance (m).
    distance_m: f64,
    reversed_law: bool,
}

struct Trace {
    /// ψ − ψ_exp (rad, wrapped) at the end.
    psi_err_end_rad: f64,
    /// |ψ − ψ_exp| over the last 5 s (rad).
    psi_err_max_tail_rad: f64,
    /// |distance − d_exp| over the last 5 s (m).
    dist_err_max_tail_m: f64,
    /// max(|x1|, |x2|) over the whole run and over the last 5 s.
    centre_err_max: f64,
    centre_err_max_tail: f64,
    /// Whether the angle law acted at every step.
    angle_law_always_active: bool,
}

/// The true state as an estimate in the level frame.
fn true_estimate(t_s: f64, r_c: &Vector3<f64>, yaw_rad: f64, r_q: &Vector3<f64>, v_q: &Vector3<f64>) -> Estimate {
    let R_ne = R_nv(yaw_rad, &CameraMount::default());
    let p_e = R_ne.inverse() * (r_q - r_c);
    let mut x = StateVector::zeros();
    x[idx::X1] = p_e.x / p_e.z;
    x[idx::X2] = p_e.y / p_e.z;
    x[idx::X3] = 1.0 / p_e.z;
    x.fixed_rows_mut::<3>(idx::POS).copy_from(r_q);
    x.fixed_rows_mut::<3>(idx::VEL).copy_from(v_q);
    Estimate {
        t_s,
        frame: Frame::Level,
        x,
        P: StateCovariance::identity() * 1e-4,
        R_ne,
        r_q_ned_m: *r_q,
        v_q_ned_mps: *v_q,
        v_q_e_mps: R_ne.inverse() * v_q,
        velocity_confident: true,
        range_m: p_e.norm(),
        q_diag: StateVector::zeros(),
        p_manoeuvre: None,
        P_size_pos_m2: nalgebra::Matrix3::zeros(),
    }
}

fn fly(case: &Case) -> Trace {
    let cfg = ControllerConfig::default();
    let psi_exp = cfg.angle_law.side.psi_exp_rad();
    let mut ibvs = Ibvs::new(cfg, VehicleLimits::from_envelope(&EnvelopeConfig::default())).unwrap();
    if case.reversed_law {
        ibvs = ibvs.with_reversed_angle_law();
    }
    // The default envelope, with the fence far enough for a 4 m/s target over the run.
    let mut envelope =
        Envelope::new(EnvelopeConfig { max_distance_from_home_m: 1000.0, ..EnvelopeConfig::default() }).unwrap();
    let home = Vector3::zeros();

    let v_q = rot_z(case.heading_rad) * Vector3::new(case.speed_mps, 0.0, 0.0);
    let mut r_q = Vector3::new(0.0, 0.0, -TARGET_HEIGHT_M);
    // Camera on bearing β = θ + ψ from the target, half a metre above it, facing it,
    // hovering: it has to catch up with the target first.
    let beta0 = case.heading_rad + psi_exp + case.psi_offset_rad;
    let mut r_c = r_q + Vector3::new(beta0.cos(), beta0.sin(), 0.0) * case.distance_m - Vector3::z() * 0.5;
    let mut yaw = wrap_pi(beta0 + std::f64::consts::PI);
    let mut v_c = Vector3::zeros();

    let t_end_s = 40.0;
    let tail_from_s = t_end_s - 5.0;
    let mut trace = Trace {
        psi_err_end_rad: f64::NAN,
        psi_err_max_tail_rad: 0.0,
        dist_err_max_tail_m: 0.0,
        centre_err_max: 0.0,
        centre_err_max_tail: 0.0,
        angle_law_always_active: true,
    };
    let steps = (t_end_s / DT_S).round() as usize;
    for k in 0..steps {
        let t = k as f64 * DT_S;
        let vehicle = VehicleState {
            r_ned_m: r_c,
            v_ned_mps: v_c,
            q_nb: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            w_b_radps: Vector3::zeros(),
        };
        let est = true_estimate(t, &r_c, yaw, &r_q, &v_q);
        let out = ibvs.command(&est, &vehicle);
        assert_eq!(out.fault, None, "t = {t}");
        let sp = envelope.limit(out.setpoint, &vehicle, home, DT_S).setpoint;
        assert!(sp.is_finite());

        let psi = out.psi_rad.expect("a moving target has a heading");
        let psi_err = wrap_pi(psi - psi_exp);
        let dist = (r_c - r_q).xy().norm();
        let centre = out.error.x.abs().max(out.error.y.abs());
        trace.angle_law_always_active &= out.angle_law_active;
        trace.centre_err_max = trace.centre_err_max.max(centre);
        if t >= tail_from_s {
            trace.psi_err_max_tail_rad = trace.psi_err_max_tail_rad.max(psi_err.abs());
            trace.dist_err_max_tail_m = trace.dist_err_max_tail_m.max((dist - cfg.d_exp_m).abs());
            trace.centre_err_max_tail = trace.centre_err_max_tail.max(centre);
        }
        trace.psi_err_end_rad = psi_err;

        // Point mass with a first-order velocity lag; yaw integrates the yaw rate.
        v_c += (sp.v_ned_mps - v_c) * (DT_S / TAU_S);
        r_c += v_c * DT_S;
        yaw = wrap_pi(yaw + sp.yaw_rate_radps * DT_S);
        r_q += v_q * DT_S;
    }
    eprintln!(
        "speed {} heading {:.0}° offset {:+.0}° reversed {}: ψ err end {:+.3}°, tail max |ψ err| {:.3}°, |d − d_exp| {:.4} m, centre max {:.4} (tail {:.5})",
        case.speed_mps,
        case.heading_rad.to_degrees(),
        case.psi_offset_rad.to_degrees(),
        case.reversed_law,
        trace.psi_err_end_rad.to_degrees(),
        trace.psi_err_max_tail_rad.to_degrees(),
        trace.dist_err_max_tail_m,
        trace.centre_err_max,
        trace.centre_err_max_tail
    );
    trace
}

fn cases(reversed_law: bool) -> Vec<Case> {
    let mut v = Vec::new();
    // With the camera starting at rest the target's speed matters (the relative motion
    // would otherwise be the same in every case: the feed-forward makes it Galilean).
    for (speed_mps, heading_deg, distance_m) in [(2.0, 0.0, 7.0), (3.0, 135.0, 4.5), (4.0, -60.0, 6.0)] {
        for offset_deg in [20.0f64, -20.0] {
            v.push(Case {
                speed_mps,
                heading_rad: f64::to_radians(heading_deg),
                psi_offset_rad: offset_deg.to_radians(),
                distance_m,
                reversed_law,
            });
        }
    }
    v
}

#[test]
fn viewing_angle_distance_and_centring_converge_from_plus_and_minus_20_degrees() {
    let d_exp = ControllerConfig::default().d_exp_m;
    for case in cases(false) {
        let tr = fly(&case);
        let tag = format!(
            "speed {} m/s, heading {:.0}°, offset {:+.0}°",
            case.speed_mps,
            case.heading_rad.to_degrees(),
            case.psi_offset_rad.to_degrees()
        );
        assert!(tr.angle_law_always_active, "{tag}: angle law gated off");
        assert!(tr.psi_err_max_tail_rad < 1f64.to_radians(), "{tag}: ψ error {:.2}° at the end", tr.psi_err_max_tail_rad.to_degrees());
        assert!(tr.dist_err_max_tail_m < 0.05, "{tag}: distance error {:.3} m (d_exp {d_exp})", tr.dist_err_max_tail_m);
        assert!(tr.centre_err_max_tail < 0.005, "{tag}: off-centre {:.4} at the end", tr.centre_err_max_tail);
        // Half the field of view is tan = 320/381 = 0.84: starting from rest next to a
        // moving target, the target stays well inside it.
        assert!(tr.centre_err_max < 0.5, "{tag}: off-centre {:.3} during the transient", tr.centre_err_max);
    }
}

#[test]
fn with_the_angle_law_sign_reversed_psi_runs_away() {
    for case in cases(true) {
        let tr = fly(&case);
        let tag = format!("speed {} m/s, offset {:+.0}°", case.speed_mps, case.psi_offset_rad.to_degrees());
        // It leaves ψ_exp and ends on the opposite side of the target (the reversed law's
        // stable point is ψ_exp + 180°).
        assert!(
            tr.psi_err_end_rad.abs() > 150f64.to_radians(),
            "{tag}: ψ error {:.1}° at the end: the sign did not matter",
            tr.psi_err_end_rad.to_degrees()
        );
    }
}

/// A target that drives straight at the camera: it stands `start_m` in front of the camera
/// (farther than d_exp, so the range loop is closing in), then from 2 s accelerates at
/// `accel_mps2` towards the camera up to `speed_mps` and keeps coming for the rest of the
/// 20 s.
/// The true state is the estimate. Returns the smallest camera-to-target distance (m) and
/// whether the keep-out acted.
fn fly_head_on(cfg: ControllerConfig, start_m: f64, speed_mps: f64, accel_mps2: f64, vehicle_tau_s: f64) -> (f64, bool) {
    let envelope_cfg = EnvelopeConfig { max_distance_from_home_m: 1000.0, ..EnvelopeConfig::default() };
    let ibvs = Ibvs::new(cfg, VehicleLimits::from_envelope(&envelope_cfg)).unwrap();
    let mut envelope = Envelope::new(envelope_cfg).unwrap();
    let home = Vector3::zeros();
    // The camera looks north at the target, which will come south.
    let mut r_q = Vector3::new(start_m, 0.0, -TARGET_HEIGHT_M);
    let mut r_c = Vector3::new(0.0, 0.0, -TARGET_HEIGHT_M - 0.5);
    let mut yaw = 0.0;
    let mut v_c = Vector3::zeros();
    let mut speed = 0.0;
    let (mut min_range_m, mut acted) = (f64::INFINITY, false);
    for k in 0..(20.0 / DT_S).round() as usize {
        let t = k as f64 * DT_S;
        if t >= 2.0 {
            speed = (speed + accel_mps2 * DT_S).min(speed_mps);
        }
        let v_q = Vector3::new(-speed, 0.0, 0.0);
        let vehicle = VehicleState {
            r_ned_m: r_c,
            v_ned_mps: v_c,
            q_nb: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            w_b_radps: Vector3::zeros(),
        };
        let out = ibvs.command(&true_estimate(t, &r_c, yaw, &r_q, &v_q), &vehicle);
        acted |= out.keep_out.is_some_and(|k| k.acted);
        // A target that has passed beside the camera has no usable depth: the flight core
        // then holds, and so does this loop.
        let sp = match out.fault {
            None => envelope.limit(out.setpoint, &vehicle, home, DT_S).setpoint,
            Some(_) => envelope.hold(&vehicle, home, DT_S).setpoint,
        };
        v_c += (sp.v_ned_mps - v_c) * (DT_S / vehicle_tau_s);
        r_c += v_c * DT_S;
        yaw = wrap_pi(yaw + sp.yaw_rate_radps * DT_S);
        r_q += v_q * DT_S;
        min_range_m = min_range_m.min((r_c - r_q).norm());
    }
    (min_range_m, acted)
}

#[test]
fn a_head_on_target_is_held_outside_the_keep_out() {
    // WHY: a target that drives at the vehicle must never reach it (issue 9: min range ≥
    // 0.5 d_exp). GIVEN a target 8–20 m ahead (the range loop closing in) that starts
    // driving at the camera at car speeds (≤ 4 m/s, the design's) with a car's 1.5 m/s²,
    // with the vehicle's velocity lag at a multirotor's 0.3 s and at the keep-out's assumed
    // 0.5 s, WHEN the controller flies it with its defaults, THEN the distance never falls
    // below the keep-out radius — and without the keep-out it does, so the keep-out is what
    // holds it. (The keep-out predicts with the estimate's constant target velocity: a
    // target that accelerates at the vehicle as hard as the envelope lets the vehicle
    // accelerate, 3 m/s², gets to 2.45 m of the 2.75 m from 12 m at 4 m/s; docs/controller.md.)
    const ACCEL_MPS2: f64 = 1.5;
    let cfg = ControllerConfig::default();
    let radius_m = cfg.keep_out.fraction_of_d_exp * cfg.d_exp_m;
    let mut without_fell_inside = false;
    for start_m in [8.0, 12.0, 20.0] {
        for speed_mps in [2.5, 4.0] {
            for vehicle_tau_s in [0.3, 0.5] {
                let (with_m, acted) = fly_head_on(cfg, start_m, speed_mps, ACCEL_MPS2, vehicle_tau_s);
                let mut off = cfg;
                off.keep_out.enabled = false;
                let (without_m, _) = fly_head_on(off, start_m, speed_mps, ACCEL_MPS2, vehicle_tau_s);
                let tag = format!("from {start_m} m at {speed_mps} m/s, τ {vehicle_tau_s} s");
                eprintln!("{tag}: min range {with_m:.2} m with the keep-out (acted {acted}), {without_m:.2} m without");
                assert!(with_m >= radius_m, "{tag}: {with_m:.2} m < {radius_m} m");
                without_fell_inside |= without_m < radius_m;
            }
        }
    }
    assert!(without_fell_inside, "no case needed the keep-out: the test proves nothing");
}
