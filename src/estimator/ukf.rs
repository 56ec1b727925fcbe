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
//!   `P⁺ = P⁻ − Bᵀ B` with `B = L⁻¹ Pxzᵀ` (`= K S Kᵀ`), symmetric by construction.
//!
//! How it is computed (the same transform as filterpy's to rounding, ~1e-13 in the golden
//! test; see `moments`): the sigma points come in pairs `x ± S_k`, so the mean and spread
//! are taken from the pair differences and curvatures, with half the outer products and
//! only their lower triangles. A model may declare rows (process) or states (measurement)
//! that are affine: the transform of an affine map is exact, so their moments come in
//! closed form from the Cholesky columns, and a measurement model is evaluated only at the
//! `2K + 1` points that move its `K` nonlinear states. Process models may propagate many
//! points at once (`propagate_columns`), for SIMD across them.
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
///
/// Rows `AFFINE_FROM..N` of `propagate` may be declared affine in the state (`F x + c`, the
/// same `F` and `c` for every state): the unscented transform of an affine map is exact, so
/// the predict takes their moments in closed form from the sigma points' square root and
/// `linear` (`F dx`) instead of from the propagated points. The result is the same transform
/// (to rounding); only rows `..AFFINE_FROM` of `propagate` are read at the sigma points.
pub trait ProcessModel<const N: usize> {
    /// First affine row (`N`, the default: none).
    const AFFINE_FROM: usize = N;
    fn propagate(&self, x: &SVector<f64, N>) -> SVector<f64, N>;
    /// `F dx` in rows `AFFINE_FROM..` (the other rows are ignored). The default differences
    /// `propagate`, which is exact for affine rows; a model overrides it for speed.
    fn linear(&self, dx: &SVector<f64, N>) -> SVector<f64, N> {
        self.propagate(dx) - self.propagate(&SVector::zeros())
    }
    /// `propagate` at every column of `xs`; a model overrides it to evaluate many states
    /// at once (SIMD across them).
    fn propagate_columns<const C: usize>(&self, xs: &SMatrix<f64, N, C>) -> SMatrix<f64, N, C> {
        let mut out = *xs;
        for (mut o, x) in out.column_iter_mut().zip(xs.column_iter()) {
            o.copy_from(&self.propagate(&x.into_owned()));
        }
        out
    }
}

/// A measurement model with `M` rows.
///
/// The model may declare that the states `AFFINE_FROM..N` enter it affinely with a constant
/// coefficient, `h(x) = g(x[..AFFINE_FROM]) + H x[AFFINE_FROM..]`. The sigma points drawn
/// from the lower Cholesky factor's columns `k ≥ AFFINE_FROM` leave the states
/// `..AFFINE_FROM` at the mean, so `h` there is `h(x̄) ± H L_k` exactly and is not evaluated:
/// `h` is called at `2 AFFINE_FROM + 1` points instead of `2N + 1`.
pub trait MeasurementModel<const N: usize, const M: usize> {
    /// First state that enters affinely (`N`, the default: none).
    const AFFINE_FROM: usize = N;
    fn measure(&self, x: &SVector<f64, N>) -> SVector<f64, M>;
    /// `H dx` for a `dx` that is zero in the states `..AFFINE_FROM`. The default differences
    /// `measure`, which is exact for such a model; a model overrides it for speed.
    fn linear(&self, dx: &SVector<f64, N>) -> SVector<f64, M> {
        self.measure(dx) - self.measure(&SVector::zeros())
    }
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
    /// Diagonal of the propagated sigma points' spread, before Q (the adaptive Q's sample
    /// needs no more, and a full matrix would be moved with every prediction).
    pub spread_diag: SVector<f64, N>,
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
        self.nis_log_det(z, R).map(|(nis, _)| nis)
    }

    /// The NIS and `ln det (Pzz + R)`: the Gaussian log likelihood of `z` is
    /// `−(nis + ln det + M ln 2π) / 2`.
    pub fn nis_log_det(&self, z: &SVector<f64, M>, R: &SMatrix<f64, M, M>) -> Result<(f64, f64), UkfError> {
        let S = self.Pzz + R;
        let l = cholesky(&S).ok_or(UkfError::InnovationNotPositiveDefinite)?;
        let e = forward_solve(&l, &(z - self.z));
        let nis = e.dot(&e);
        let log_det = 2.0 * (0..M).map(|i| l[(i, i)].ln()).sum::<f64>();
        if nis.is_finite() && log_det.is_finite() { Ok((nis, log_det)) } else { Err(UkfError::NonFinite) }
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

/// The scaled square root of a belief's covariance. The sigma points are `x`, `x + S_k` and
/// `x − S_k`, `S_k` the columns of `S`; `S` is lower triangular, so `S_k` is zero above row
/// `k` (what lets an affine tail of a measurement model go unevaluated).
struct SigmaRoot<const N: usize> {
    x: SVector<f64, N>,
    /// Lower Cholesky factor of `(n + λ) P`.
    S: SMatrix<f64, N, N>,
    jittered: bool,
}

impl<const N: usize> SigmaRoot<N> {
    fn column(&self, k: usize) -> SVector<f64, N> {
        SVector::from_column_slice(&self.S.as_slice()[k * N..(k + 1) * N])
    }

    /// All sigma points as columns: `x`, then `x + S_k`, then `x − S_k` (`L = 2N + 1`).
    fn points<const L: usize>(&self) -> SMatrix<f64, N, L> {
        let mut p = [[0.0; N]; L];
        let x = self.x.as_slice();
        p[0].copy_from_slice(x);
        for (k, sk) in self.S.as_slice().chunks_exact(N).enumerate() {
            for (i, (xi, si)) in x.iter().zip(sk).enumerate() {
                p[1 + k][i] = xi + si;
                p[1 + N + k][i] = xi - si;
            }
        }
        SMatrix::from(p)
    }

    /// The sigma point `x + S_k` (`sign` 1) or `x − S_k` (`sign` −1).
    fn point(&self, k: usize, sign: f64) -> SVector<f64, N> {
        let mut p = self.x;
        for (pi, si) in p.iter_mut().zip(&self.S.as_slice()[k * N..(k + 1) * N]) {
            *pi += sign * si;
        }
        p
    }
}

/// A function's values at the sigma points, grouped by pairs: the centre value `y0` and, per
/// column `k` of the square root, the difference `D_k = y(x + S_k) − y(x − S_k)` and the
/// curvature `A_k = y(x + S_k) + y(x − S_k) − 2 y0`. Where the function is affine, `A` is
/// zero: in the columns from `a_cols` on or in the rows from `a_rows` on (the bounds are
/// arguments, not fields, so that they stay compile-time constants where they are).
struct Pairs<const R: usize, const N: usize> {
    y0: [f64; R],
    D: [[f64; R]; N],
    A: [[f64; R]; N],
}

impl<const R: usize, const N: usize> Pairs<R, N> {
    fn new(y0: [f64; R]) -> Self {
        Self { y0, D: [[0.0; R]; N], A: [[0.0; R]; N] }
    }

    /// Stores the pair `(y(x + S_k), y(x − S_k))` of column `k`, rows `..rows`.
    #[inline(always)]
    fn set(&mut self, k: usize, plus: &[f64], minus: &[f64], rows: usize) {
        for i in 0..rows {
            self.D[k][i] = plus[i] - minus[i];
            self.A[k][i] = (plus[i] - self.y0[i]) + (minus[i] - self.y0[i]);
        }
    }

    fn is_finite(&self) -> bool {
        all_finite(&self.y0) && all_finite(self.D.as_flattened()) && all_finite(self.A.as_flattened())
    }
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

    /// The sigma points of a belief as columns (`x`, then `x + S_k`, then `x − S_k`), and
    /// whether jitter was needed.
    pub fn sigma_points(&self, b: &Belief<N>) -> Result<(SMatrix<f64, N, L>, bool), UkfError> {
        let root = self.sigma_root(b)?;
        Ok((root.points(), root.jittered))
    }

    #[inline(always)]
    fn sigma_root(&self, b: &Belief<N>) -> Result<SigmaRoot<N>, UkfError> {
        let mut w = b.P.data.0;
        for v in w.as_flattened_mut() {
            *v *= self.scale;
        }
        if factor_in_place(&mut w) {
            return Ok(SigmaRoot { x: b.x, S: SMatrix::from(w), jittered: false });
        }
        let (S, jittered) = cholesky_lower(&(b.P * self.scale))?;
        Ok(SigmaRoot { x: b.x, S, jittered })
    }

    /// Predict with process model `f` and additive process noise `Q`.
    pub fn predict<F: ProcessModel<N>>(&self, prior: &Belief<N>, f: &F, Q: &SMatrix<f64, N, N>) -> Result<Prediction<N>, UkfError> {
        let root = self.sigma_root(prior)?;
        let nonlinear = F::AFFINE_FROM.min(N);
        let ys = f.propagate_columns(&root.points::<L>());
        let y = |j: usize| &ys.as_slice()[j * N..(j + 1) * N];
        // Every pair has a curvature in the nonlinear rows; the affine rows have none and
        // their difference is 2 F S_k.
        let mut pairs = Pairs::<N, N>::new(ys.column(0).into_owned().into());
        for k in 0..N {
            pairs.set(k, y(1 + k), y(1 + N + k), nonlinear);
            if nonlinear < N {
                let g = f.linear(&root.column(k));
                for i in nonlinear..N {
                    pairs.D[k][i] = 2.0 * g[i];
                }
            }
        }
        if !pairs.is_finite() {
            return Err(UkfError::NonFinite);
        }
        let (x, spread) = self.moments(&pairs, N, nonlinear);
        Ok(Prediction { belief: Belief { x, P: spread + Q }, spread_diag: spread.diagonal(), jittered: root.jittered })
    }

    /// The measurement predicted from `predicted` (sigma points redrawn from it).
    pub fn predict_measurement<const M: usize, H: MeasurementModel<N, M>>(
        &self,
        predicted: &Belief<N>,
        h: &H,
    ) -> Result<MeasurementPrediction<N, M>, UkfError> {
        let root = self.sigma_root(predicted)?;
        let nonlinear = H::AFFINE_FROM.min(N);
        let mut pairs = Pairs::<M, N>::new(h.measure(&root.x).into());
        for k in 0..N {
            if k < nonlinear {
                pairs.set(k, h.measure(&root.point(k, 1.0)).as_slice(), h.measure(&root.point(k, -1.0)).as_slice(), M);
            } else {
                // S_k is zero in the nonlinear states: h(x ± S_k) = h(x) ± H S_k.
                let g = h.linear(&root.column(k));
                for i in 0..M {
                    pairs.D[k][i] = 2.0 * g[i];
                }
            }
        }
        if !pairs.is_finite() {
            return Err(UkfError::NonFinite);
        }
        let (z, Pzz) = self.moments(&pairs, nonlinear, M);
        // The state deviations are 0 and ±S_k, with equal weights W: Pxz = W Σ_k S_k D_kᵀ.
        let Pxz = lower_times_pairs(&root.S, self.wc[1], &pairs.D);
        Ok(MeasurementPrediction { z, Pzz, Pxz, jittered: root.jittered })
    }

    /// Mean `Σ Wm_i y_i` and spread `Σ Wc_i (y_i − ȳ)(y_i − ȳ)ᵀ` of the values at the sigma
    /// points, regrouped by pairs. With `W` the weight of every non-central point
    /// (`Wm_0 + 2N W = 1`): `ȳ = y0 + W Σ A_k`; with `c = y0 − ȳ` and `m_k = c + A_k / 2` (the
    /// mean of a pair's two deviations, which are `m_k ± D_k / 2`),
    /// `spread = Wc_0 c cᵀ + 2W Σ_k m_k m_kᵀ + (W/2) Σ_k D_k D_kᵀ`. Exactly the unscented
    /// transform, with half the outer products (and only their lower triangles).
    #[inline(always)]
    fn moments<const R: usize>(&self, p: &Pairs<R, N>, cols: usize, rows: usize) -> (SVector<f64, R>, SMatrix<f64, R, R>) {
        let w = self.wc[1];
        let (cols, rows) = (cols.min(N), rows.min(R));
        let mut c = [0.0; R];
        for a in &p.A[..cols] {
            for (ci, ai) in c[..rows].iter_mut().zip(a) {
                *ci -= w * ai;
            }
        }
        let mut mean = p.y0;
        for (mi, ci) in mean.iter_mut().zip(&c) {
            *mi -= ci;
        }
        let mut spread = [[0.0; R]; R];
        for d in &p.D {
            add_outer_lower(&mut spread, 0.5 * w, d, R);
        }
        // Pairs without curvature have m_k = c.
        add_outer_lower(&mut spread, self.wc[0] + 2.0 * w * (N - cols) as f64, &c, rows);
        for a in &p.A[..cols] {
            let mut m = c;
            for (mi, ai) in m[..rows].iter_mut().zip(a) {
                *mi += 0.5 * ai;
            }
            add_outer_lower(&mut spread, 2.0 * w, &m, rows);
        }
        (SVector::from(mean), mirror_lower(spread))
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
        // With S = L Lᵀ and B = L⁻¹ Pxzᵀ: K = Pxz S⁻¹ = (L⁻ᵀ B)ᵀ and K S Kᵀ = Bᵀ B. The
        // solves run on rows: the rows of Pxzᵀ are Pxz's columns, those of Kᵀ K's.
        let mut B = mp.Pxz.data.0;
        forward_rows(&l, &mut B);
        // P⁺ = P⁻ − Bᵀ B, as rank-one updates by the rows of B, in the lower triangle.
        let mut P = predicted.P.data.0;
        for r in &B {
            add_outer_lower(&mut P, -1.0, r, N);
        }
        // Then B becomes Kᵀ, in place.
        back_rows(&l, &mut B);
        let K = SMatrix::<f64, N, M>::from(B);
        let nu = z - mp.z;
        let e = forward_solve(&l, &nu);
        let nis = e.dot(&e);
        let x = predicted.x + K * nu;
        let belief = Belief { x, P: mirror_lower(P) };
        if !(belief.is_finite() && nis.is_finite()) {
            return Err(UkfError::NonFinite);
        }
        Ok(Correction { belief, innovation: nu, S, K, nis })
    }
}

/// `out += w a aᵀ` in the lower triangle of the leading `rows × rows` block (`out[j][i]` is
/// row `i`, column `j`).
#[inline(always)]
fn add_outer_lower<const R: usize>(out: &mut [[f64; R]; R], w: f64, a: &[f64; R], rows: usize) {
    for j in 0..rows {
        let s = w * a[j];
        for (o, ai) in out[j][j..rows].iter_mut().zip(&a[j..rows]) {
            *o += s * ai;
        }
    }
}

/// The symmetric matrix whose lower triangle is `lower`'s.
fn mirror_lower<const R: usize>(lower: [[f64; R]; R]) -> SMatrix<f64, R, R> {
    let mut m = SMatrix::from(lower);
    for j in 0..R {
        for i in 0..j {
            m[(i, j)] = m[(j, i)];
        }
    }
    m
}

/// `w Σ_k S_k D_kᵀ` (full-length columns: the zeros above the diagonal of a lower-triangular
/// `S` cost less than loops of varying length).
fn lower_times_pairs<const N: usize, const M: usize>(S: &SMatrix<f64, N, N>, w: f64, D: &[[f64; M]; N]) -> SMatrix<f64, N, M> {
    let mut out = [[0.0; N]; M];
    for (sk, dk) in S.as_slice().chunks_exact(N).zip(D) {
        for (col, dj) in out.iter_mut().zip(dk) {
            let s = w * dj;
            for (o, si) in col.iter_mut().zip(sk) {
                *o += s * si;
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
    let mut w = a.data.0;
    factor_in_place(&mut w).then(|| SMatrix::from(w))
}

/// The Cholesky factorisation in place: `w` (column-major, `w[j][i]` is entry `(i, j)`)
/// holds `A`'s lower triangle on entry and `L` on return, upper triangle zeroed; `false`
/// (and `w` garbage) unless `A` is numerically positive definite. Computed as
/// `A = L̃ D L̃ᵀ`, then `L = L̃ √D`: the chain from one pivot to the next is a reciprocal
/// and two products, with no square root in it (these small factorisations are
/// latency-bound). The lower triangle holds `L̃ D` while it runs, the upper one `L̃ᵀ`.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // entries are read across the diagonal: (i, k) and (k, j)
fn factor_in_place<const D: usize>(w: &mut [[f64; D]; D]) -> bool {
    for j in 0..D {
        for i in j..D {
            let mut s = w[j][i];
            for k in 0..j {
                s -= w[i][k] * w[k][j];
            }
            w[j][i] = s;
        }
        let d = w[j][j];
        if !(d > 0.0) {
            return false;
        }
        let inv = 1.0 / d;
        for i in j + 1..D {
            w[i][j] = w[j][i] * inv;
        }
    }
    for j in 0..D {
        let r = w[j][j].sqrt();
        w[j][j] = r;
        for i in j + 1..D {
            w[j][i] = w[i][j] * r;
            w[i][j] = 0.0;
        }
    }
    true
}

/// Solves `L Lᵀ X = B` by forward and back substitution, `L` from `cholesky`.
pub fn cholesky_solve<const D: usize, const K: usize>(l: &SMatrix<f64, D, D>, b: &SMatrix<f64, D, K>) -> SMatrix<f64, D, K> {
    back_solve(l, &forward_solve(l, b))
}

/// Solves `L X = B` (forward substitution), `L` lower triangular.
pub fn forward_solve<const D: usize, const K: usize>(l: &SMatrix<f64, D, D>, b: &SMatrix<f64, D, K>) -> SMatrix<f64, D, K> {
    let mut rows = b.transpose().data.0;
    forward_rows(l, &mut rows);
    SMatrix::<f64, K, D>::from(rows).transpose()
}

/// Solves `Lᵀ X = B` (back substitution), `L` lower triangular.
pub fn back_solve<const D: usize, const K: usize>(l: &SMatrix<f64, D, D>, b: &SMatrix<f64, D, K>) -> SMatrix<f64, D, K> {
    let mut rows = b.transpose().data.0;
    back_rows(l, &mut rows);
    SMatrix::<f64, K, D>::from(rows).transpose()
}

/// `L X = B` with `B` and `X` as rows (`rows[i]` is row `i`): each step is AXPYs across all
/// right-hand sides at once.
fn forward_rows<const D: usize, const K: usize>(l: &SMatrix<f64, D, D>, rows: &mut [[f64; K]; D]) {
    for i in 0..D {
        let (done, rest) = rows.split_at_mut(i);
        let row = &mut rest[0];
        for (k, xk) in done.iter().enumerate() {
            let lik = l[(i, k)];
            for (r, x) in row.iter_mut().zip(xk) {
                *r -= lik * x;
            }
        }
        let inv = 1.0 / l[(i, i)];
        for r in row.iter_mut() {
            *r *= inv;
        }
    }
}

/// `Lᵀ X = B` with `B` and `X` as rows.
fn back_rows<const D: usize, const K: usize>(l: &SMatrix<f64, D, D>, rows: &mut [[f64; K]; D]) {
    for i in (0..D).rev() {
        let (head, done) = rows.split_at_mut(i + 1);
        let row = &mut head[i];
        for (k, xk) in done.iter().enumerate() {
            let lki = l[(i + 1 + k, i)];
            for (r, x) in row.iter_mut().zip(xk) {
                *r -= lki * x;
            }
        }
        let inv = 1.0 / l[(i, i)];
        for r in row.iter_mut() {
            *r *= inv;
        }
    }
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

    /// `Σ_k w_k m_k` over the columns `m_k`.
    fn weighted_mean<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>, w: &SVector<f64, C>) -> SVector<f64, R> {
        m * w
    }

    /// Subtracts `v` from every column of `m`, in place.
    fn subtract_from_columns<const R: usize, const C: usize>(m: &mut SMatrix<f64, R, C>, v: &SVector<f64, R>) {
        for mut col in m.column_iter_mut() {
            col -= v;
        }
    }

    /// `Σ_k w_k a_k b_kᵀ` over the columns of `a` and `b`.
    fn weighted_outer<const R: usize, const C: usize, const K: usize>(
        a: &SMatrix<f64, R, K>,
        w: &SVector<f64, K>,
        b: &SMatrix<f64, C, K>,
    ) -> SMatrix<f64, R, C> {
        (0..K).fold(SMatrix::zeros(), |acc, k| acc + a.column(k) * b.column(k).transpose() * w[k])
    }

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

    /// The textbook unscented transform of the sigma points' images `ys` (columns).
    fn textbook<const R: usize, const C: usize>(ys: &SMatrix<f64, R, C>, u: &Ukf<3, C>) -> (SVector<f64, R>, SMatrix<f64, R, R>) {
        let y = weighted_mean(ys, u.mean_weights());
        let mut d = *ys;
        subtract_from_columns(&mut d, &y);
        (y, weighted_outer(&d, u.covariance_weights(), &d))
    }

    /// Nonlinear in the first state; the other rows are affine (in all three states).
    struct Curved<const DECLARED: bool>;
    impl<const DECLARED: bool> ProcessModel<3> for Curved<DECLARED> {
        const AFFINE_FROM: usize = if DECLARED { 1 } else { 3 };
        fn propagate(&self, x: &SVector<f64, 3>) -> SVector<f64, 3> {
            SVector::<f64, 3>::new(x[0].sin() + x[1] * x[2], x[1] + 0.1 * x[2] + 0.5, 2.0 * x[2] - 0.3 * x[0] - 1.0)
        }
    }
    /// Nonlinear in the first state, affine in the others with constant coefficients.
    struct Bent<const DECLARED: bool>;
    impl<const DECLARED: bool> MeasurementModel<3, 2> for Bent<DECLARED> {
        const AFFINE_FROM: usize = if DECLARED { 1 } else { 3 };
        fn measure(&self, x: &SVector<f64, 3>) -> SVector<f64, 2> {
            SVector::<f64, 2>::new(x[0] * x[0] + 3.0 * x[1] - x[2] + 4.0, (0.7 * x[0]).exp() + 0.5 * x[2])
        }
    }

    fn belief3() -> Belief<3> {
        let A = SMatrix::<f64, 3, 3>::new(0.9, 0.0, 0.0, 0.4, 0.7, 0.0, -0.3, 0.2, 0.5);
        Belief { x: SVector::<f64, 3>::new(0.4, -1.2, 2.0), P: A * A.transpose() }
    }

    #[test]
    fn the_predict_is_the_textbook_unscented_transform_with_or_without_affine_rows() {
        for u in [Ukf::<3, 7>::new(1.0, 2.0, 0.0).unwrap(), Ukf::<3, 7>::new(0.3, 2.0, 1.0).unwrap()] {
            let b = belief3();
            let (s, _) = u.sigma_points(&b).unwrap();
            let ys = SMatrix::<f64, 3, 7>::from_fn(|i, j| Curved::<false>.propagate(&s.column(j).into_owned())[i]);
            let (y, spread) = textbook(&ys, &u);
            let Q = SMatrix::<f64, 3, 3>::identity() * 0.01;
            let plain = u.predict(&b, &Curved::<false>, &Q).unwrap();
            let affine = u.predict(&b, &Curved::<true>, &Q).unwrap();
            for p in [plain, affine] {
                assert!((p.belief.x - y).norm() < 1e-12 && (p.spread_diag - spread.diagonal()).norm() < 1e-12, "{p:?}");
                assert!((p.belief.P - (spread + Q)).norm() < 1e-12);
            }
        }
    }

    #[test]
    fn the_measurement_prediction_is_the_textbook_transform_without_evaluating_the_affine_tail() {
        for u in [Ukf::<3, 7>::new(1.0, 2.0, 0.0).unwrap(), Ukf::<3, 7>::new(0.3, 2.0, 1.0).unwrap()] {
            let b = belief3();
            let (s, _) = u.sigma_points(&b).unwrap();
            let zs = SMatrix::<f64, 2, 7>::from_fn(|i, j| Bent::<false>.measure(&s.column(j).into_owned())[i]);
            let (z, Pzz) = textbook(&zs, &u);
            let mut dx = s;
            subtract_from_columns(&mut dx, &b.x);
            let mut dz = zs;
            subtract_from_columns(&mut dz, &z);
            let Pxz = weighted_outer(&dx, u.covariance_weights(), &dz);
            for mp in [u.predict_measurement(&b, &Bent::<false>).unwrap(), u.predict_measurement(&b, &Bent::<true>).unwrap()] {
                assert!((mp.z - z).norm() < 1e-12 && (mp.Pzz - Pzz).norm() < 1e-12 && (mp.Pxz - Pxz).norm() < 1e-12, "{mp:?}");
            }
        }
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
