#![allow(non_snake_case)]
//! The process model against the geometry it claims to describe: move a 3-D target and a
//! camera with a random twist, project, differentiate numerically, and compare with the
//! paper's eq. `dynamic` (DESIGN.md "Estimator") — for random states and twists. Then the
//! RK4 integration over a real interval against the exact projected geometry.

use boxtrack::estimator::synthetic::Rng;
use boxtrack::estimator::target::{features_of_point, state_derivative, CameraMotion, TargetProcess};
use boxtrack::estimator::ukf::ProcessModel;
use boxtrack::estimator::StateVector;
use nalgebra::{Rotation3, Vector3};

/// A random scene: camera pose and twist, target position and velocity.
struct Scene {
    motion: CameraMotion,
    r_c0: Vector3<f64>,
    r_q0: Vector3<f64>,
    v_q: Vector3<f64>,
}

fn random_vec(rng: &mut Rng, a: f64) -> Vector3<f64> {
    Vector3::new(rng.range(-a, a), rng.range(-a, a), rng.range(-a, a))
}

fn scene(rng: &mut Rng) -> Scene {
    let R_ne0 = Rotation3::new(random_vec(rng, 3.0));
    let r_c0 = random_vec(rng, 20.0);
    // A target in front of the camera: depth 2–30 m, within ±0.6 of the depth sideways.
    let z = rng.range(2.0, 30.0);
    let p_e = Vector3::new(rng.range(-0.6, 0.6) * z, rng.range(-0.6, 0.6) * z, z);
    Scene {
        motion: CameraMotion { R_ne0, w_e_radps: random_vec(rng, 1.0), v_c_ned_mps: random_vec(rng, 3.0) },
        r_c0,
        r_q0: r_c0 + R_ne0 * p_e,
        v_q: random_vec(rng, 4.0),
    }
}

impl Scene {
    /// The true state at `t` from the geometry: project the target into the moved camera.
    fn state_at(&self, t: f64) -> StateVector {
        let r_c = self.r_c0 + self.motion.v_c_ned_mps * t;
        let r_q = self.r_q0 + self.v_q * t;
        let p_e = self.motion.R_ne_at(t).inverse() * (r_q - r_c);
        let f = features_of_point(&p_e);
        StateVector::from([f.x, f.y, f.z, r_q.x, r_q.y, r_q.z, self.v_q.x, self.v_q.y, self.v_q.z])
    }
}

#[test]
fn the_derivative_matches_finite_differences_of_the_projection() {
    let mut rng = Rng::new(42);
    for case in 0..500 {
        let s = scene(&mut rng);
        let h = 1e-5;
        let numeric = (s.state_at(h) - s.state_at(-h)) / (2.0 * h);
        let R_en = s.motion.R_ne0.inverse();
        let analytic = state_derivative(&s.state_at(0.0), &(R_en * s.v_q), &(R_en * s.motion.v_c_ned_mps), &s.motion.w_e_radps);
        for i in 0..3 {
            let scale = numeric[i].abs().max(1e-3);
            assert!(
                (analytic[i] - numeric[i]).abs() < 1e-6 * scale,
                "case {case}, row {i}: analytic {} numeric {}",
                analytic[i],
                numeric[i]
            );
        }
        assert!((analytic.fixed_rows::<3>(3) - s.v_q).norm() < 1e-12);
        assert!(analytic.fixed_rows::<3>(6).norm() == 0.0);
    }
}

#[test]
fn rk4_over_a_step_reproduces_the_geometry() {
    let mut rng = Rng::new(7);
    for (dt, tol) in [(0.02, 1e-6), (0.2, 1e-3)] {
        let mut worst = 0.0f64;
        for _ in 0..300 {
            let s = scene(&mut rng);
            let x = TargetProcess::new(&s.motion, dt).propagate(&s.state_at(0.0));
            let truth = s.state_at(dt);
            for i in 0..9 {
                worst = worst.max((x[i] - truth[i]).abs() / truth[i].abs().max(1e-2));
            }
        }
        println!("dt {dt}: worst relative error {worst:.2e}");
        assert!(worst < tol, "dt {dt}: {worst:e}");
    }
}
