//! The whole loop in simulation, on short pieces of the built-in scenarios: it must track,
//! it must be deterministic, and the things that make it work (the viewing-angle law's
//! sign, coasting through blackouts) must show when they are broken.

use boxtrack::geometry::{wrap_pi, Frame};
use boxtrack::sim::closed_loop::{run, RunOutput, Variant};
use boxtrack::sim::metrics::Metrics;
use boxtrack::sim::scenario::Scenario;

fn scenario(name: &str, duration_s: f64) -> Scenario {
    let (mut s, _) = Scenario::load(name).expect("built-in scenario");
    s.duration_s = duration_s;
    s
}

fn sim(s: &Scenario, v: Variant) -> RunOutput {
    run(s, &v, &mut |_| {}).expect("run")
}

/// Mean |ψ − ψ_exp| (deg) over the ticks after `from_s` where ψ is defined.
fn mean_angle_error_deg(out: &RunOutput, from_s: f64) -> f64 {
    let errs: Vec<f64> = out
        .samples
        .iter()
        .filter(|s| s.t_s >= from_s)
        .filter_map(|s| s.psi_rad)
        .map(|psi| wrap_pi(psi + std::f64::consts::FRAC_PI_2).abs().to_degrees())
        .collect();
    assert!(errs.len() > 100, "ψ must be defined for most of the run ({} ticks)", errs.len());
    errs.iter().sum::<f64>() / errs.len() as f64
}

/// The first 30 s of the paper's scenario (time-varying velocity, up to 3.2 m/s with
/// turns): the target stays in view, the estimate is within a few per cent of range, and
/// the distance is held. A lost target, a diverging distance or a broken estimator fails.
#[test]
fn paper_opening_is_tracked() {
    let out = sim(&scenario("paper", 30.0), Variant::default());
    let m = &out.metrics;
    assert!(m.in_fov_pct >= 99.5, "{m:?}");
    // Measured (seed 1): 3.3% mean, 6.3% p95, 0.19 m/s, 0.37 m. A lost target gives tens of
    // per cent and metres.
    assert!(m.pos_err_pct_mean < 5.0 && m.pos_err_pct_p95 < 10.0, "{m:?}");
    assert!(m.vel_rmse < 0.35, "{m:?}");
    assert!(m.dist_err_rms < 0.6, "{m:?}");
    assert_eq!(m.estimator_resets, 0, "{m:?}");
    assert!(mean_angle_error_deg(&out, 10.0) < 20.0);
}

/// The paper's real-camera formulation must also track (it is the comparison baseline).
#[test]
fn camera_frame_also_tracks() {
    let out = sim(&scenario("paper", 20.0), Variant { frame: Some(Frame::Camera), ..Variant::default() });
    let m = &out.metrics;
    assert!(m.in_fov_pct >= 99.0 && m.pos_err_pct_mean < 5.0, "{m:?}");
}

/// With the viewing-angle law's sign reversed, the camera is pushed away from the target's
/// side instead of towards it: the viewing angle must end up far from −90°.
#[test]
fn reversed_angle_law_loses_the_side_view() {
    let s = scenario("paper", 30.0);
    let good = sim(&s, Variant::default());
    let bad = sim(&s, Variant { reverse_angle_law: true, ..Variant::default() });
    let (e_good, e_bad) = (mean_angle_error_deg(&good, 10.0), mean_angle_error_deg(&bad, 10.0));
    assert!(e_good < 20.0, "correct sign: mean |ψ − ψ_exp| = {e_good:.1}°");
    assert!(e_bad > 45.0 && e_bad > 3.0 * e_good, "reversed sign must fail: {e_bad:.1}° vs {e_good:.1}°");
}

fn without_wall(m: &Metrics) -> Metrics {
    Metrics { wall_s: 0.0, ..m.clone() }
}

/// Same seed, same numbers (everything but the wall time); another seed, other numbers.
#[test]
fn runs_are_deterministic_per_seed() {
    let s = scenario("paper", 8.0);
    let a = sim(&s, Variant { seed: Some(7), ..Variant::default() });
    let b = sim(&s, Variant { seed: Some(7), ..Variant::default() });
    let c = sim(&s, Variant { seed: Some(8), ..Variant::default() });
    assert_eq!(without_wall(&a.metrics), without_wall(&b.metrics));
    assert_eq!(
        serde_json::to_string(&without_wall(&a.metrics)).unwrap(),
        serde_json::to_string(&without_wall(&b.metrics)).unwrap()
    );
    assert_ne!(a.metrics.pos_err_pct_mean, c.metrics.pos_err_pct_mean);
}

/// Blackouts of 2–3 s, flown with `run`'s rules (the sim drives the flight core): the loop
/// coasts on the prediction for up to `coast_s` (4.5 s), so it flies through each blackout and
/// sees the target again after every one of them, re-acquiring it within a second of its
/// reappearance, with at most one re-initialisation per blackout (a prediction that drifted
/// too far for the gate) and no lost episode.
#[test]
fn every_blackout_is_followed_by_reacquisition() {
    let out = sim(&scenario("occlusions", 40.0), Variant::default());
    let m = &out.metrics;
    assert!(m.occlusions >= 2, "{m:?}");
    assert_eq!(m.reacquired, m.occlusions, "{m:?}");
    assert!(m.max_reacquire_s < 1.0, "{m:?}");
    assert!(m.estimator_resets <= m.occlusions as u64, "a blackout shorter than coast_s is flown through: {m:?}");
    assert_eq!(m.no_estimate_pct, 0.0, "the target was never dropped: {m:?}");
}

/// Setpoints never stop: every tick has a finite setpoint, including those without a box.
#[test]
fn setpoints_are_finite_on_every_tick() {
    let out = sim(&scenario("occlusions", 15.0), Variant::default());
    assert!(out.samples.iter().any(|s| s.is_frame && s.bbox.is_none()));
    assert!(out.samples.iter().all(|s| s.setpoint.is_finite()));
}

/// The filter is consistent on the paper's first 60 s (3 seeds): the world-block ANEES lies
/// near its expectation 6 (χ²(18)/3 gives [2.74, 10.5] for a perfectly matched filter;
/// [3, 13] is asserted: the estimate's covariance holds the size's share,
/// `Estimate::P_size_pos_m2`, the prior's 30 % while the low camera cannot measure the size,
/// which is conservative where the configured size is right — measured 3.46 — and without
/// the share the size's ≈ 0.5 % of range cost ANEES 8.8 → 10.7) and the box NIS averages
/// near its dimension 3. The previous diagonal-Q filter had NIS 0.09 and ANEES
/// 20 (docs/sim.md): it fails both.
#[test]
fn paper_filter_is_consistent() {
    let s = scenario("paper", 60.0);
    let runs: Vec<Metrics> = (1..=3).map(|seed| sim(&s, Variant { seed: Some(seed), ..Variant::default() }).metrics).collect();
    let anees = runs.iter().map(|m| m.anees).sum::<f64>() / 3.0;
    let nis = runs.iter().map(|m| m.nis_mean).sum::<f64>() / 3.0;
    assert!((3.0..=13.0).contains(&anees), "ANEES {anees}: {runs:?}");
    assert!((2.4..=3.6).contains(&nis), "NIS mean {nis}: {runs:?}");
    for m in &runs {
        assert!(m.nis_out_pct < 10.0 && m.pos_err_pct_mean < 2.0 && m.vel_rmse < 0.15, "{m:?}");
    }
}

/// The manoeuvre model's floor (`manoeuvre.accel_floor_rel`): on `brake` with a detector
/// four times quieter than the configured 2 px, the adaptive Q learns a near-zero
/// acceleration while the car cruises, and a manoeuvre model only `accel_scale` times that
/// could not follow the 3 m/s² brake at 17 s: its boxes were rejected, the track reset, and
/// the reset kept the cruising velocity. With the floor at the prior's ×4 the brake is
/// followed without a reset. Measured (seed 1, 20 s): 0 resets and velocity RMSE 0.15 m/s
/// over 17–20 s; with the floor off, 11 resets and 3.2 m/s.
#[test]
fn a_brake_seen_at_half_a_pixel_is_followed_without_a_reset() {
    let run_with = |floor: Option<f64>| {
        let mut s = scenario("brake", 20.0);
        s.detector.edge_noise_px = 0.5;
        if let Some(f) = floor {
            s.estimator.manoeuvre.accel_floor_rel = f;
        }
        let out = sim(&s, Variant::default());
        let errs: Vec<f64> = out.samples.iter().filter(|s| s.t_s >= 17.0).filter_map(|s| s.vel_err_mps()).collect();
        assert!(errs.len() > 100, "tracking through the brake ({} samples)", errs.len());
        (out.metrics.estimator_resets, (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt())
    };
    let (resets, vel) = run_with(None);
    let (resets_off, vel_off) = run_with(Some(0.0));
    eprintln!("floor: {resets} resets, {vel:.3} m/s; off: {resets_off} resets, {vel_off:.3} m/s");
    assert!(resets == 0 && vel < 0.3, "with the floor: {resets} resets, {vel} m/s");
    assert!(resets_off > 0 && vel_off > 3.0 * vel, "without it: {resets_off} resets, {vel_off} m/s");
}

/// The manoeuvre model (`estimator::imm`, issue 9): on `brake`, while the car cruises at a
/// steady 4 m/s (12–17 s) the quiet model explains the boxes, and within a second of the
/// 3 m/s² brake that starts at 17 s the manoeuvre model takes over. Measured (seed 1): mean
/// 0.05 while cruising, 0.92 at 0.36 s into the brake. Without the IMM there is no
/// probability at all; with the manoeuvre model no noisier than the quiet one, both explain
/// the boxes alike and the probability stays at its stationary 1/3.
#[test]
fn the_manoeuvre_model_takes_over_within_a_second_of_a_hard_brake() {
    let out = sim(&scenario("brake", 20.0), Variant::default());
    let p = |from: f64, to: f64| -> Vec<f64> { out.samples.iter().filter(|s| s.t_s >= from && s.t_s < to).filter_map(|s| s.p_manoeuvre).collect() };
    let cruising = p(12.0, 17.0);
    assert!(cruising.len() > 200, "the IMM must run while tracking ({} samples)", cruising.len());
    let mean = cruising.iter().sum::<f64>() / cruising.len() as f64;
    assert!(mean < 0.2, "cruising: mean manoeuvre probability {mean}");
    let braking = p(17.0, 18.0);
    let first_high = out.samples.iter().find(|s| s.t_s >= 17.0 && s.p_manoeuvre.is_some_and(|p| p > 0.8)).map(|s| s.t_s - 17.0);
    assert!(first_high.is_some_and(|dt| dt <= 1.0), "braking: the manoeuvre model must exceed 0.8 within 1 s (first at {first_high:?} s; max in the first second {:?})", braking.iter().copied().fold(f64::NAN, f64::max));
}

/// A pedestrian (0.5 m long) yaws at 120 °/s and turns on the spot: its heading's walk is the
/// reference car's scaled to its length (`TargetConfig::length_scale`). Told a car's yaw
/// instead (20 °/√s, a 5-m least turning radius), the box model's heading cannot follow its
/// turns, and with sharp 0.5-px boxes the filter is over-confident through every turn.
/// Measured on `pedestrian` at 0.5 px, seed 1: ANEES 2.5 / 0.14 m/s scaled, 31 / 0.18 m/s
/// with the car's yaw.
#[test]
fn a_pedestrian_s_heading_follows_its_turns_on_the_spot() {
    let mut s = scenario("pedestrian", 40.0);
    s.detector.edge_noise_px = 0.5;
    let scaled = sim(&s, Variant::default()).metrics;
    let k = s.estimator.target.length_scale();
    s.estimator.target.heading_rate_std_dps *= k;
    s.estimator.target.heading_turn_radius_m /= k;
    let car_yaw = sim(&s, Variant::default()).metrics;
    eprintln!("scaled: ANEES {:.2} {:.3} m/s; car's yaw: ANEES {:.2} {:.3} m/s", scaled.anees, scaled.vel_rmse, car_yaw.anees, car_yaw.vel_rmse);
    assert!(scaled.anees < 0.3 * car_yaw.anees, "{scaled:?} against {car_yaw:?}");
    assert!(scaled.vel_rmse < car_yaw.vel_rmse, "{scaled:?} against {car_yaw:?}");
    assert_eq!(scaled.estimator_resets, 0, "{scaled:?}");
}

/// The box model's heading while standing, and the velocity, on `stop-and-go` at 5 px with
/// and without the velocity-direction gate `TargetConfig::heading_velocity_snr`: without it,
/// each brake's last second (the speed down to the velocity's noise, a range rate 0.5 m/s
/// off) walks the heading 30° off, the stopped car keeps it, and the wrong box model biases
/// the position the standing car is tracked at. A box is the same turned by π, so the
/// heading's error is taken modulo a half turn. Measured (seed 3, 45 s): 7.9° standing and
/// 0.263 m/s gated, 26.0° and 0.398 m/s without.
fn standing_heading_and_velocity(snr: f64) -> (f64, f64) {
    let mut s = scenario("stop-and-go", 45.0);
    s.detector.edge_noise_px = 5.0;
    s.seed = 3;
    s.estimator.target.heading_velocity_snr = snr;
    let out = sim(&s, Variant::default());
    let standing: Vec<f64> = out
        .samples
        .iter()
        .filter(|x| x.t_s >= s.metrics.settle_s && x.truth_v_ned_mps.norm() < 1e-6)
        .filter_map(|x| x.est_heading_rad.map(|h| (0.5 * wrap_pi(2.0 * (h - x.truth_heading_rad))).to_degrees()))
        .collect();
    assert!(standing.len() > 500, "the car must stand and be tracked ({} samples)", standing.len());
    let rms = (standing.iter().map(|d| d * d).sum::<f64>() / standing.len() as f64).sqrt();
    (rms, out.metrics.vel_rmse)
}

#[test]
fn a_braking_car_s_slow_velocity_does_not_turn_its_heading() {
    let (heading, vel) = standing_heading_and_velocity(boxtrack::estimator::EstimatorConfig::default().target.heading_velocity_snr);
    let (heading_off, vel_off) = standing_heading_and_velocity(0.0);
    eprintln!("gated: {heading:.1}° standing, {vel:.3} m/s; ungated: {heading_off:.1}°, {vel_off:.3} m/s");
    assert!(heading < 0.5 * heading_off, "{heading} against {heading_off}");
    assert!(vel < vel_off, "{vel} against {vel_off}");
}

/// The first 10 s of `paper` with a car 1.3 times the model's, on seeds 1 to 9, with the
/// velocity's direction a heading measurement from `heading_velocity_min_age_s` of the track's
/// age: the fewest of the seeds' in-view shares and their resets. A fresh track's velocity is
/// made of its first boxes' range error while its σ_v already says it is known; measured
/// with the age at 0, on seed 9 it dragged the heading 70° off in 0.1 s, the shape's window
/// followed and the track was lost and restarted 6 times in the 10 s (over the whole run it
/// never came back: 0 % of the frames fully in view).
fn bigger_car_start(min_age_s: f64) -> (f64, u64) {
    let mut worst = (f64::INFINITY, 0);
    for seed in 1..=9 {
        let mut s = scenario("paper", 10.0);
        s.seed = seed;
        s.target.length_m *= 1.3;
        s.target.width_m *= 1.3;
        s.target.height_m *= 1.3;
        s.estimator.target.heading_velocity_min_age_s = min_age_s;
        let m = sim(&s, Variant::default()).metrics;
        worst = (worst.0.min(m.in_fov_pct), worst.1 + m.estimator_resets);
    }
    worst
}

#[test]
fn a_fresh_track_s_velocity_does_not_turn_its_heading() {
    let (in_view, resets) = bigger_car_start(boxtrack::estimator::EstimatorConfig::default().target.heading_velocity_min_age_s);
    let (in_view_off, resets_off) = bigger_car_start(0.0);
    eprintln!("default: {in_view:.1} % in view at worst, {resets} resets; at age 0: {in_view_off:.1} %, {resets_off}");
    assert!(in_view >= 99.0 && resets == 0, "{in_view} % in view, {resets} resets");
    assert!(resets_off > 0, "the test must see the failure it guards against: {resets_off} resets");
}
