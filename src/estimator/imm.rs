//! The interacting multiple model (Blom & Bar-Shalom, 1988): a bank of filters on one state,
//! each with its own process model, mixed at every step by the probability that the target
//! follows it.
//!
//! Owns: the model probabilities, their Markov switching over an interval, the mixing of the
//! models' beliefs before a predict, the probabilities' Bayes update from each model's
//! innovation likelihood, and the moment-matched combination. Must never: know the target
//! model, run a filter, or return a probability that is not finite (a failed update keeps
//! the prior ones).
//!
//! The models (`tracker`): the paper's constant velocity, and the same with its white
//! acceleration `accel_scale` times stronger — a manoeuvre (braking, a turn's start and
//! end, a swerve) is a burst of acceleration the quiet model calls impossible. Tried
//! first and not kept: a coordinated turn at a rate measured from the track (docs/estimator.md).
//!
//! One step, for models `j` with probabilities `μ_j` and switching matrix `Π` over the
//! interval (`Π_ij` = P(model j now | model i before)):
//! 1. `c_j = Σ_i Π_ij μ_i`; each model starts from the mixture `Σ_i μ_{i|j} (x_i, P_i)` with
//!    `μ_{i|j} = Π_ij μ_i / c_j` (`mix`);
//! 2. each model predicts and, with a box, updates (the caller);
//! 3. `μ_j ∝ c_j Λ_j` with `Λ_j` the Gaussian likelihood of the box under model j
//!    (`posterior`); without a box, `μ_j = c_j`;
//! 4. the estimate is the moment-matched mixture (`combine`).
//!
//! Switching over an interval `dt`: model `j` is left at the rate `λ_j = 1 / sojourn_j`, a
//! continuous-time Markov chain, whose two-state transition over `dt` is exactly
//! `Π_ij = π_j + (δ_ij − π_j) exp(−(λ_0 + λ_1) dt)` with `π_j = sojourn_j / Σ sojourn` its
//! stationary probabilities. So ten steps of 0.02 s switch as one of 0.2 s: the
//! probabilities do not depend on the frame rate.

use nalgebra::SVector;

use super::ukf::Belief;

/// Number of models: the paper's constant velocity, quiet and manoeuvring.
pub const N_MODELS: usize = 2;
/// The constant-velocity model (the paper's).
pub const CV: usize = 0;
/// The manoeuvre model: constant velocity with a stronger white acceleration.
pub const MANOEUVRE: usize = 1;

/// The models' probabilities.
pub type Probabilities = [f64; N_MODELS];

/// The switching matrix over `dt_s`: row `i` is where model `i` goes.
pub fn transition(dt_s: f64, sojourn_s: &[f64; N_MODELS]) -> [[f64; N_MODELS]; N_MODELS] {
    let pi = stationary(sojourn_s);
    let decay = (-dt_s.max(0.0) * (1.0 / sojourn_s[0] + 1.0 / sojourn_s[1])).exp();
    std::array::from_fn(|i| std::array::from_fn(|j| pi[j] + ((i == j) as u8 as f64 - pi[j]) * decay))
}

/// The probabilities the switching keeps for ever (what a track starts with): each model's
/// share of the time, `sojourn_j / Σ sojourn`.
pub fn stationary(sojourn_s: &[f64; N_MODELS]) -> Probabilities {
    let total: f64 = sojourn_s.iter().sum();
    std::array::from_fn(|j| sojourn_s[j] / total)
}

/// Step 1: the predicted probabilities `c` and each model's mixed starting belief.
pub fn mix<const N: usize>(
    beliefs: &[Belief<N>; N_MODELS],
    mu: &Probabilities,
    pi: &[[f64; N_MODELS]; N_MODELS],
) -> (Probabilities, [Belief<N>; N_MODELS]) {
    let c: Probabilities = std::array::from_fn(|j| (0..N_MODELS).map(|i| pi[i][j] * mu[i]).sum());
    let mixed = std::array::from_fn(|j| {
        let w: [f64; N_MODELS] = std::array::from_fn(|i| if c[j] > 0.0 { pi[i][j] * mu[i] / c[j] } else { (i == j) as u8 as f64 });
        combine(beliefs, &w)
    });
    (c, mixed)
}

/// Step 3: the probabilities after a box, from the predicted ones and each model's log
/// likelihood of it. `None` (keep `c`) if nothing finite comes out.
pub fn posterior(c: &Probabilities, log_likelihood: &[f64; N_MODELS]) -> Option<Probabilities> {
    let top = log_likelihood.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !top.is_finite() {
        return None;
    }
    let w: [f64; N_MODELS] = std::array::from_fn(|j| c[j] * (log_likelihood[j] - top).exp());
    let total: f64 = w.iter().sum();
    let mu: Probabilities = std::array::from_fn(|j| w[j] / total);
    (total > 0.0 && mu.iter().all(|m| m.is_finite())).then_some(mu)
}

/// Step 4 (and the mixing of step 1): the Gaussian with the mixture's mean and covariance,
/// `x = Σ w_j x_j`, `P = Σ w_j (P_j + (x_j − x)(x_j − x)ᵀ)`, for weights summing to one.
/// The spread of the means is summed by pairs, `Σ_j w_j d_j d_jᵀ = Σ_{i<j} w_i w_j δ_ij δ_ijᵀ`
/// with `δ_ij = x_i − x_j`: the same matrix with one outer product for two models instead of
/// two, and no mean subtracted first.
pub fn combine<const N: usize>(beliefs: &[Belief<N>; N_MODELS], w: &[f64; N_MODELS]) -> Belief<N> {
    let x = mean(beliefs, w);
    let mut P = beliefs[0].P * w[0];
    for j in 1..N_MODELS {
        P += beliefs[j].P * w[j];
    }
    for i in 0..N_MODELS {
        for j in i + 1..N_MODELS {
            let (d, s) = (beliefs[i].x - beliefs[j].x, w[i] * w[j]);
            // Element by element, so that `P` stays exactly symmetric.
            for c in 0..N {
                for r in c..N {
                    let v = s * (d[r] * d[c]);
                    P[(r, c)] += v;
                    if r != c {
                        P[(c, r)] += v;
                    }
                }
            }
        }
    }
    Belief { x, P }
}

/// The mixture's mean alone, `Σ w_j x_j`.
pub fn mean<const N: usize>(beliefs: &[Belief<N>; N_MODELS], w: &[f64; N_MODELS]) -> SVector<f64, N> {
    (0..N_MODELS).fold(SVector::zeros(), |acc, j| acc + beliefs[j].x * w[j])
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix2, Vector2 as V2};

    fn b(x: [f64; 2], p: f64) -> Belief<2> {
        Belief { x: V2::from(x), P: Matrix2::identity() * p }
    }

    #[test]
    fn switching_keeps_probability_and_does_not_depend_on_the_frame_rate() {
        let s = [8.0, 4.0];
        let one = transition(0.2, &s);
        for row in one {
            assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        }
        // Ten steps of 0.02 s switch as one of 0.2 s.
        let small = transition(0.02, &s);
        let mut ten = [[1.0, 0.0], [0.0, 1.0]];
        for _ in 0..10 {
            ten = std::array::from_fn(|i| std::array::from_fn(|j| (0..N_MODELS).map(|k| ten[i][k] * small[k][j]).sum()));
        }
        for i in 0..N_MODELS {
            for j in 0..N_MODELS {
                assert!((ten[i][j] - one[i][j]).abs() < 1e-12, "{ten:?} vs {one:?}");
            }
        }
        // Model 0 is left at the rate 1 / 8 s.
        assert!(((1.0 - small[0][0]) / 0.02 - 1.0 / 8.0).abs() < 1e-3);
        // The stationary probabilities are a fixed point.
        let mu = stationary(&s);
        let (c, _) = mix(&[b([0.0, 0.0], 1.0), b([1.0, 0.0], 1.0)], &mu, &one);
        for j in 0..N_MODELS {
            assert!((c[j] - mu[j]).abs() < 1e-12);
        }
    }

    #[test]
    fn combining_matches_the_mixture_moments() {
        let beliefs = [b([0.0, 0.0], 1.0), b([2.0, 0.0], 1.0)];
        let m = combine(&beliefs, &[0.5, 0.5]);
        assert_eq!(m.x, V2::new(1.0, 0.0));
        // 1 + the spread of ±1 about the mean along x; 1 along y.
        assert!((m.P[(0, 0)] - 2.0).abs() < 1e-12 && (m.P[(1, 1)] - 1.0).abs() < 1e-12 && m.P[(0, 1)] == 0.0);
        // One model with all the weight is itself.
        assert_eq!(combine(&beliefs, &[0.0, 1.0]), beliefs[1]);
    }

    #[test]
    fn the_likelier_model_gains_probability_and_nothing_finite_keeps_the_prior() {
        let c = [0.7, 0.3];
        let mu = posterior(&c, &[-10.0, -2.0]).unwrap();
        assert!(mu[1] > 0.99, "{mu:?}");
        assert!((mu.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // Equal likelihoods change nothing, however small.
        let same = posterior(&c, &[-800.0, -800.0]).unwrap();
        assert!((same[0] - 0.7).abs() < 1e-12);
        assert_eq!(posterior(&c, &[f64::NAN, f64::NEG_INFINITY]), None);
    }
}
