//! A statically sized unscented Kalman filter, additive-noise form (Wan & van der Merwe).
//!
//! Owns: sigma points, the unscented transform, the Cholesky-based correction. Must never:
//! allocate, know the target model, hold time or state between calls (it holds only its
//! weights: every operation is value to value), or return a non-finite belief without an
//! error.
//!
//! Conventions, chosen to match filterpy's `UnscentedKalmanFilter` +
//! `MerweScaledSigmaPoints` (the golden oracle, `tests/golden/filterpy_ukf.py`):
//! - `N` states, `L = 2N + 1` sigma points (stable Rust cannot compute `2N + 1` in a type, so
//!   `L` is a parameter checked at compile time), `M` measurement rows per call.
//! - Sigma points `x`, `x + γ L_i`, `x − γ L_i` with `L_i` the COLUMNS of the lower Cholesky
//!   factor of `P` (the paper's code used rows: wrong unless `P` is diagonal), γ = √(n + λ).
//! - Predict: propagate, mean and spread `S_pred = Σ Wc (ξ − x̄)(ξ − x̄)ᵀ`, then `P⁻ = S_pred + Q`.
//! - Update: sigma points are REDRAWN from `(x⁻, P⁻)` (filterpy does this after predict), so
//!   the predicted measurement sees Q. `K = Pxz S⁻¹` through a Cholesky solve, no inverse;
//!   `P⁺ = P⁻ − K Pxzᵀ`, symmetrised.
//!
//! References: E. Wan, R. van der Merwe, "The unscented Kalman filter for nonlinear
//! estimation" (2000); filterpy 2.0.0 `kalman/UKF.py`, `kalman/sigma_points.py`.

use nalgebra::{SMatrix, SVector};

/// What can go wrong numerically. The caller decides what to do (the target estimator
/// resets and reinitialises from the next box).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum UkfError {
    #[error("the state covariance is not positive definite, even with jitter")]
    CovarianceNotPositiveDefinite,
    #[error("the innovation covariance is not positive definite")]
    InnovationNotPositiveDefinite,
    #[error("a model returned a non-finite value")]
    NonFinite,
    #[error("sigma-point parameters give n + λ ≤ 0")]
    BadParameters,
}

/// A process model: one state → the state after the interval the model was built for.
pub trait ProcessModel<const N: usize> {
    fn propagate(&self, x: &SVector<f64, N>) -> SVector<f64, N>;
}

/// A measurement model with `M` rows.
pub trait MeasurementModel<const N: usize, const M: usize> {
    fn measure(&self, x: &SVector<f64, N>) -> SVector<f64, M>;
}

/// A Gaussian belief: mean and covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Belief<const N: usize> {
    pub x: SVector<f64, N>,
    pub P: SMatrix<f64, N, N>,
}

impl<const N: usize> Belief<N> {
    pub fn is_finite(&self) -> bool {
        all_finite(self.x.as_slice()) && all_finite(self.P.as_slice())
    }
}

/// The result of a predict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction<const N: usize> {
    /// `x⁻` and `P⁻ = S_pred + Q`.
    pub belief: Belief<N>,
    /// Spread of the propagated sigma points, before Q.
    pub spread: SMatrix<f64, N, N>,
    /// Whether the prior's Cholesky needed jitter.
    pub jittered: bool,
}

/// The predicted measurement of a belief, without measurement noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasurementPrediction<const N: usize, const M: usize> {
    pub z: SVector<f64, M>,
    /// Spread of the measurement sigma points (S without R).
    pub Pzz: SMatrix<f64, M, M>,
    /// Cross covariance state × measurement.
    pub Pxz: SMatrix<f64, N, M>,
    /// Whether the predicted covariance's Cholesky needed jitter.
    pub jittered: bool,
}

impl<const N: usize, const M: usize> MeasurementPrediction<N, M> {
    /// The same prediction restricted to `rows` (a marginal of the unscented transform is
    /// the transform of the selected rows, so this equals predicting with a smaller model).
    pub fn rows<const K: usize>(&self, rows: [usize; K]) -> MeasurementPrediction<N, K> {
        MeasurementPrediction {
            z: SVector::from_fn(|i, _| self.z[rows[i]]),
            Pzz: SMatrix::from_fn(|i, j| self.Pzz[(rows[i], rows[j])]),
            Pxz: SMatrix::from_fn(|i, j| self.Pxz[(i, rows[j])]),
            jittered: self.jittered,
        }
    }

    /// Normalised innovation squared of `z` with noise `R`: `νᵀ (Pzz + R)⁻¹ ν`.
    pub fn nis(&self, z: &SVector<f64, M>, R: &SMatrix<f64, M, M>) -> Result<f64, UkfError> {
        let S = self.Pzz + R;
        let l = cholesky(&S).ok_or(UkfError::InnovationNotPositiveDefinite)?;
        let nu = z - self.z;
        let nis = nu.dot(&cholesky_solve(&l, &nu));
        if nis.is_finite() { Ok(nis) } else { Err(UkfError::NonFinite) }
    }
}

/// The result of an update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction<const N: usize, const M: usize> {
    pub belief: Belief<N>,
    /// `z − ẑ`.
    pub innovation: SVector<f64, M>,
    /// Innovation covariance `Pzz + R`.
    pub S: SMatrix<f64, M, M>,
    pub K: SMatrix<f64, N, M>,
    /// `νᵀ S⁻¹ ν`.
    pub nis: f64,
}

/// Sigma points and the scaled square root they were drawn with.
struct SigmaSet<const N: usize, const L: usize> {
    points: SMatrix<f64, N, L>,
    /// Lower Cholesky factor of `(n + λ) P`.
    sqrt: SMatrix<f64, N, N>,
    jittered: bool,
}

/// Relative jitter levels tried when a covariance is not numerically positive definite
/// (times the mean diagonal, plus a tiny absolute term).
const JITTER_REL: [f64; 3] = [1e-12, 1e-9, 1e-6];

/// The filter: parameters and weights only.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ukf<const N: usize, const L: usize> {
    wm: SVector<f64, L>,
    wc: SVector<f64, L>,
    /// n + λ.
    scale: f64,
}

impl<const N: usize, const L: usize> Ukf<N, L> {
    const SIZES_AGREE: () = assert!(L == 2 * N + 1, "L must be 2N + 1");

    /// Scaled sigma points with `alpha`, `beta`, `kappa` (filterpy `MerweScaledSigmaPoints`).
    pub fn new(alpha: f64, beta: f64, kappa: f64) -> Result<Self, UkfError> {
        #[allow(clippy::let_unit_value)]
        let () = Self::SIZES_AGREE;
        let n = N as f64;
        let lambda = alpha * alpha * (n + kappa) - n;
        let scale = n + lambda;
        if !(scale > 0.0 && scale.is_finite()) {
            return Err(UkfError::BadParameters);
        }
        let wi = 0.5 / scale;
        let mut wm = SVector::<f64, L>::repeat(wi);
        let mut wc = SVector::<f64, L>::repeat(wi);
        wm[0] = lambda / scale;
        wc[0] = lambda / scale + (1.0 - alpha * alpha + beta);
        Ok(Self { wm, wc, scale })
    }

    pub fn mean_weights(&self) -> &SVector<f64, L> {
        &self.wm
    }
    pub fn covariance_weights(&self) -> &SVector<f64, L> {
        &self.wc
    }

    /// The sigma points of a belief as columns, and whether jitter was needed.
    pub fn sigma_points(&self, b: &Belief<N>) -> Result<(SMatrix<f64, N, L>, bool), UkfError> {
        self.sigma_set(b).map(|s| (s.points, s.jittered))
    }

    fn sigma_set(&self, b: &Belief<N>) -> Result<SigmaSet<N, L>, UkfError> {
        let (sqrt, jittered) = cholesky_lower(&(b.P * self.scale))?;
        let mut points = SMatrix::<f64, N, L>::zeros();
        let x = b.x.as_slice();
        // Column 0 is x, columns 1..=N are x + L_k, columns N+1..=2N are x − L_k.
        let (centre, rest) = points.as_mut_slice().split_at_mut(N);
        centre.copy_from_slice(x);
        let (plus, minus) = rest.split_at_mut(N * N);
        for ((p, m), lk) in plus.chunks_exact_mut(N).zip(minus.chunks_exact_mut(N)).zip(sqrt.as_slice().chunks_exact(N)) {
            for (((pi, mi), xi), li) in p.iter_mut().zip(m.iter_mut()).zip(x).zip(lk) {
                *pi = xi + li;
                *mi = xi - li;
            }
        }
        Ok(SigmaSet { points, sqrt, jittered })
    }

    /// Predict with process model `f` and additive process noise `Q`.
    pub fn predict(
        &self,
        prior: &Belief<N>,
        f: &impl ProcessModel<N>,
        Q: &SMatrix<f64, N, N>,
    ) -> Result<Prediction<N>, UkfError> {
        let (sigmas, jittered) = self.sigma_points(prior)?;
        let mut prop = SMatrix::<f64, N, L>::zeros();
        for i in 0..L {
            prop.set_column(i, &f.propagate(&sigmas.column(i).into_owned()));
        }
        if !all_finite(prop.as_slice()) {
            return Err(UkfError::NonFinite);
        }
        let x = weighted_mean(&prop, &self.wm);
        subtract_from_columns(&mut prop, &x);
        let spread = symmetric(&weighted_outer(&prop, &self.wc, &prop));
        Ok(Prediction { belief: Belief { x, P: spread + Q }, spread, jittered })
    }

    /// The measurement predicted from `predicted` (sigma points redrawn from it).
    pub fn predict_measurement<const M: usize>(
        &self,
        predicted: &Belief<N>,
        h: &impl MeasurementModel<N, M>,
    ) -> Result<MeasurementPrediction<N, M>, UkfError> {
        let sig = self.sigma_set(predicted)?;
        let mut zs = SMatrix::<f64, M, L>::zeros();
        for i in 0..L {
            zs.set_column(i, &h.measure(&sig.points.column(i).into_owned()));
        }
        if !all_finite(zs.as_slice()) {
            return Err(UkfError::NonFinite);
        }
        // The state deviations are exactly 0 and ±√((n+λ)P) columns, and the outer weights
        // are equal: Pxz = W_i Σ_k L_k (z_{k+1} − z_{N+k+1})ᵀ (the mean cancels).
        let mut dz_pairs = SMatrix::<f64, M, N>::zeros();
        for k in 0..N {
            dz_pairs.set_column(k, &(zs.column(k + 1) - zs.column(N + k + 1)));
        }
        let Pxz = weighted_outer(&sig.sqrt, &SVector::<f64, N>::repeat(self.wc[1]), &dz_pairs);
        let z = weighted_mean(&zs, &self.wm);
        subtract_from_columns(&mut zs, &z);
        let Pzz = symmetric(&weighted_outer(&zs, &self.wc, &zs));
        Ok(MeasurementPrediction { z, Pzz, Pxz, jittered: sig.jittered })
    }

    /// Fuse measurement `z` with noise `R` into `predicted`, given its measurement prediction.
    pub fn correct<const M: usize>(
        &self,
        predicted: &Belief<N>,
        mp: &MeasurementPrediction<N, M>,
        z: &SVector<f64, M>,
        R: &SMatrix<f64, M, M>,
    ) -> Result<Correction<N, M>, UkfError> {
        let S = mp.Pzz + R;
        let l = cholesky(&S).ok_or(UkfError::InnovationNotPositiveDefinite)?;
        // K = Pxz S⁻¹  ⇔  S Kᵀ = Pxzᵀ (S symmetric).
        let K = cholesky_solve(&l, &mp.Pxz.transpose()).transpose();
        let nu = z - mp.z;
        let nis = nu.dot(&cholesky_solve(&l, &nu));
        let x = predicted.x + K * nu;
        let P = symmetric(&(predicted.P - K * mp.Pxz.transpose()));
        let belief = Belief { x, P };
        if !(belief.is_finite() && nis.is_finite()) {
            return Err(UkfError::NonFinite);
        }
        Ok(Correction { belief, innovation: nu, S, K, nis })
    }
}

/// `Σ_k w_k m_k` over the columns `m_k`.
fn weighted_mean<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>, w: &SVector<f64, C>) -> SVector<f64, R> {
    let mut out = [0.0; R];
    for (col, wk) in m.as_slice().chunks_exact(R).zip(w.iter()) {
        for (o, v) in out.iter_mut().zip(col) {
            *o += wk * v;
        }
    }
    SVector::from(out)
}

/// Subtracts `v` from every column of `m`, in place.
fn subtract_from_columns<const R: usize, const C: usize>(m: &mut SMatrix<f64, R, C>, v: &SVector<f64, R>) {
    for col in m.as_mut_slice().chunks_exact_mut(R) {
        for (c, vi) in col.iter_mut().zip(v.iter()) {
            *c -= vi;
        }
    }
}

/// `Σ_k w_k a_k b_kᵀ` over the columns of `a` and `b`, written as column AXPYs over
/// contiguous memory so the compiler vectorises it (nalgebra's generic product for these
/// small static shapes does not).
fn weighted_outer<const R: usize, const C: usize, const K: usize>(
    a: &SMatrix<f64, R, K>,
    w: &SVector<f64, K>,
    b: &SMatrix<f64, C, K>,
) -> SMatrix<f64, R, C> {
    let mut out = [[0.0; R]; C];
    for ((ak, bk), wk) in a.as_slice().chunks_exact(R).zip(b.as_slice().chunks_exact(C)).zip(w.iter()) {
        for (col, bjk) in out.iter_mut().zip(bk) {
            let s = wk * bjk;
            for (o, aik) in col.iter_mut().zip(ak) {
                *o += s * aik;
            }
        }
    }
    SMatrix::from(out)
}

/// Whether every value is finite: `v − v` is 0 for a finite `v` and NaN otherwise, so one
/// branch-free pass (that the compiler vectorises) replaces a branch per element.
#[allow(clippy::eq_op)]
fn all_finite(values: &[f64]) -> bool {
    let mut acc = [0.0f64; 4];
    let mut chunks = values.chunks_exact(4);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v - v;
        }
    }
    let rest: f64 = chunks.remainder().iter().map(|v| v - v).sum();
    (acc[0] + acc[1] + acc[2] + acc[3] + rest).is_finite()
}

/// `(A + Aᵀ)/2`.
pub fn symmetric<const D: usize>(a: &SMatrix<f64, D, D>) -> SMatrix<f64, D, D> {
    SMatrix::from_fn(|i, j| 0.5 * (a[(i, j)] + a[(j, i)]))
}

/// Lower Cholesky factor `L` (`L Lᵀ = A`) of a symmetric matrix, from its lower triangle;
/// `None` unless it is numerically positive definite (a NaN fails too). Written out for
/// these small static sizes (nalgebra's generic factorisation and solves cost several
/// times more here).
pub fn cholesky<const D: usize>(a: &SMatrix<f64, D, D>) -> Option<SMatrix<f64, D, D>> {
    // cols[j][i] = L(i, j): column-major, like SMatrix.
    let mut cols = [[0.0f64; D]; D];
    for j in 0..D {
        let mut d = a[(j, j)];
        for c in &cols[..j] {
            d -= c[j] * c[j];
        }
        if !(d > 0.0) {
            return None;
        }
        let ljj = d.sqrt();
        cols[j][j] = ljj;
        for i in j + 1..D {
            let mut s = a[(i, j)];
            for c in &cols[..j] {
                s -= c[i] * c[j];
            }
            cols[j][i] = s / ljj;
        }
    }
    Some(SMatrix::from(cols))
}

/// Solves `L Lᵀ X = B` by forward and back substitution, `L` from `cholesky`.
pub fn cholesky_solve<const D: usize, const K: usize>(l: &SMatrix<f64, D, D>, b: &SMatrix<f64, D, K>) -> SMatrix<f64, D, K> {
    let mut x = *b;
    for col in x.as_mut_slice().chunks_exact_mut(D) {
        for i in 0..D {
            let mut s = col[i];
            for k in 0..i {
                s -= l[(i, k)] * col[k];
            }
            col[i] = s / l[(i, i)];
        }
        for i in (0..D).rev() {
            let mut s = col[i];
            for k in i + 1..D {
                s -= l[(k, i)] * col[k];
            }
            col[i] = s / l[(i, i)];
        }
    }
    x
}

/// Lower Cholesky factor of a symmetric matrix, with a jitter fallback: returns the factor
/// and whether jitter was needed, or an error when even the largest jitter fails.
pub fn cholesky_lower<const D: usize>(a: &SMatrix<f64, D, D>) -> Result<(SMatrix<f64, D, D>, bool), UkfError> {
    if let Some(l) = cholesky(a) {
        return Ok((l, false));
    }
    if !all_finite(a.as_slice()) {
        return Err(UkfError::CovarianceNotPositiveDefinite);
    }
    let sym = symmetric(a);
    let mean_diag = (sym.trace() / D as f64).abs().max(f64::MIN_POSITIVE);
    for rel in JITTER_REL {
        let jittered = sym + SMatrix::<f64, D, D>::identity() * (rel * mean_diag + 1e-300);
        if let Some(l) = cholesky(&jittered) {
            return Ok((l, true));
        }
    }
    Err(UkfError::CovarianceNotPositiveDefinite)
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Linear;
    impl ProcessModel<2> for Linear {
        fn propagate(&self, x: &SVector<f64, 2>) -> SVector<f64, 2> {
            SVector::<f64, 2>::new(x[0] + 0.1 * x[1], x[1])
        }
    }
    struct First;
    impl MeasurementModel<2, 1> for First {
        fn measure(&self, x: &SVector<f64, 2>) -> SVector<f64, 1> {
            SVector::<f64, 1>::new(x[0])
        }
    }

    fn belief() -> Belief<2> {
        Belief { x: SVector::<f64, 2>::new(1.0, 2.0), P: SMatrix::<f64, 2, 2>::new(2.0, 0.5, 0.5, 1.0) }
    }

    #[test]
    fn weights_sum_to_one_and_are_non_negative_at_alpha_one() {
        let u = Ukf::<9, 19>::new(1.0, 2.0, 0.0).unwrap();
        assert!((u.mean_weights().sum() - 1.0).abs() < 1e-14);
        assert!(u.mean_weights().iter().chain(u.covariance_weights().iter()).all(|w| *w >= 0.0));
        // α = 1e-3 (the paper's code) gives W0 ≈ −10⁶.
        let bad = Ukf::<9, 19>::new(1e-3, 2.0, 0.0).unwrap();
        assert!(bad.mean_weights()[0] < -9.9e5);
    }

    #[test]
    fn sigma_points_reproduce_mean_and_covariance() {
        let u = Ukf::<2, 5>::new(0.5, 2.0, 1.0).unwrap();
        let b = belief();
        let (s, jit) = u.sigma_points(&b).unwrap();
        assert!(!jit);
        let x = weighted_mean(&s, u.mean_weights());
        let mut d = s;
        subtract_from_columns(&mut d, &x);
        // With β = 2 the central covariance weight differs, but Σ Wc dev devᵀ still gives P
        // because the central deviation is zero.
        let P = weighted_outer(&d, u.covariance_weights(), &d);
        assert!((x - b.x).norm() < 1e-12);
        assert!((P - b.P).norm() < 1e-12);
    }

    #[test]
    fn linear_models_give_the_kalman_filter() {
        let u = Ukf::<2, 5>::new(1.0, 2.0, 0.0).unwrap();
        let b = belief();
        let Q = SMatrix::<f64, 2, 2>::identity() * 0.01;
        let pred = u.predict(&b, &Linear, &Q).unwrap();
        let F = SMatrix::<f64, 2, 2>::new(1.0, 0.1, 0.0, 1.0);
        assert!((pred.belief.x - F * b.x).norm() < 1e-12);
        assert!((pred.belief.P - (F * b.P * F.transpose() + Q)).norm() < 1e-12);
        let mp = u.predict_measurement(&pred.belief, &First).unwrap();
        let z = SVector::<f64, 1>::new(1.5);
        let R = SMatrix::<f64, 1, 1>::new(0.3);
        let c = u.correct(&pred.belief, &mp, &z, &R).unwrap();
        let H = SMatrix::<f64, 1, 2>::new(1.0, 0.0);
        let Pm = pred.belief.P;
        let S = H * Pm * H.transpose() + R;
        let K = Pm * H.transpose() / S[0];
        assert!((c.belief.x - (pred.belief.x + K * (z - H * pred.belief.x))).norm() < 1e-12);
        assert!((c.belief.P - (Pm - K * H * Pm)).norm() < 1e-12);
        assert!((c.nis - (z - H * pred.belief.x)[0].powi(2) / S[0]).abs() < 1e-12);
    }

    #[test]
    fn jitter_rescues_a_semidefinite_covariance_and_fails_on_an_indefinite_one() {
        let psd = SMatrix::<f64, 2, 2>::new(1.0, 1.0, 1.0, 1.0);
        let (_, jit) = cholesky_lower(&psd).unwrap();
        assert!(jit);
        let indefinite = SMatrix::<f64, 2, 2>::new(1.0, 0.0, 0.0, -1.0);
        assert_eq!(cholesky_lower(&indefinite), Err(UkfError::CovarianceNotPositiveDefinite));
        let nan = SMatrix::<f64, 2, 2>::new(f64::NAN, 0.0, 0.0, 1.0);
        assert!(cholesky_lower(&nan).is_err());
    }

    #[test]
    fn the_weighted_outer_product_is_a_weighted_matrix_product() {
        let a = SMatrix::<f64, 3, 5>::from_fn(|i, j| (i as f64 + 1.0) * (j as f64 - 2.0).powi(2) - 0.3 * j as f64);
        let b = SMatrix::<f64, 2, 5>::from_fn(|i, j| (i as f64 - 0.5) * (j as f64 + 1.0).sqrt());
        let w = SVector::<f64, 5>::from([0.1, -0.2, 0.3, 0.4, 2.0]);
        let expect = a * SMatrix::<f64, 5, 5>::from_diagonal(&w) * b.transpose();
        assert!((weighted_outer(&a, &w, &b) - expect).norm() < 1e-13);
        assert!((weighted_mean(&a, &w) - a * w).norm() < 1e-13);
    }

    #[test]
    fn all_finite_finds_any_nan_or_infinity() {
        let mut v = [1.0; 11];
        assert!(all_finite(&v));
        for i in 0..v.len() {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                v[i] = bad;
                assert!(!all_finite(&v), "{i} {bad}");
                v[i] = 1.0;
            }
        }
        assert!(all_finite(&[f64::MAX, -f64::MAX, f64::MIN_POSITIVE]));
    }

    #[test]
    fn cholesky_factors_and_solves() {
        let a = SMatrix::<f64, 3, 3>::new(4.0, 2.0, 0.6, 2.0, 5.0, 1.0, 0.6, 1.0, 3.0);
        let l = cholesky(&a).unwrap();
        assert!((l * l.transpose() - a).norm() < 1e-14);
        assert!(l[(0, 1)] == 0.0 && l[(0, 2)] == 0.0 && l[(1, 2)] == 0.0);
        let b = SMatrix::<f64, 3, 2>::new(1.0, -2.0, 0.5, 3.0, -1.0, 0.25);
        assert!((a * cholesky_solve(&l, &b) - b).norm() < 1e-14);
        assert!(cholesky(&SMatrix::<f64, 2, 2>::new(1.0, 2.0, 2.0, 1.0)).is_none());
        assert!(cholesky(&SMatrix::<f64, 1, 1>::new(f64::NAN)).is_none());
    }

    #[test]
    fn selecting_rows_equals_a_smaller_model() {
        struct Both;
        impl MeasurementModel<2, 2> for Both {
            fn measure(&self, x: &SVector<f64, 2>) -> SVector<f64, 2> {
                SVector::<f64, 2>::new(x[0] * x[1], x[1].sin())
            }
        }
        struct Second;
        impl MeasurementModel<2, 1> for Second {
            fn measure(&self, x: &SVector<f64, 2>) -> SVector<f64, 1> {
                SVector::<f64, 1>::new(x[1].sin())
            }
        }
        let u = Ukf::<2, 5>::new(1.0, 2.0, 0.0).unwrap();
        let a = u.predict_measurement(&belief(), &Both).unwrap().rows([1]);
        let b = u.predict_measurement(&belief(), &Second).unwrap();
        assert!((a.z - b.z).norm() < 1e-14 && (a.Pzz - b.Pzz).norm() < 1e-14 && (a.Pxz - b.Pxz).norm() < 1e-14);
    }
}
