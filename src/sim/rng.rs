//! The simulator's own pseudo-random numbers: xoshiro256** seeded through splitmix64, and
//! normal deviates by Marsaglia's polar method.
//!
//! Owns: every random number the simulator draws. Must never: read entropy from the
//! environment, or use a platform maths function whose last bit may differ between machines.
//!
//! Determinism: the integer stream is fully specified (Blackman & Vigna's reference
//! algorithms). The normals use only IEEE-754 basic operations (+, −, ×, ÷, sqrt, all
//! correctly rounded) and a portable `ln` written here, so the same seed gives the same bits on
//! any machine — unlike Box–Muller through `f64::ln`/`f64::cos`, whose results depend on the
//! platform's libm.

/// splitmix64: expands one 64-bit seed into well-mixed words (used to seed xoshiro).
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// xoshiro256**: the generator behind every simulated random event.
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
    /// The second deviate of the last polar-method pair.
    spare_normal: Option<f64>,
}

impl Rng {
    /// A generator for `seed`, on an independent `stream` (e.g. one per noise source, so that
    /// changing how often one source is drawn does not shift the others).
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut sm = SplitMix64::new(seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
        let s = [sm.next_u64(), sm.next_u64(), sm.next_u64(), sm.next_u64()];
        Self { s, spare_normal: None }
    }

    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1), 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// True with probability `p`.
    pub fn bernoulli(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// Standard normal deviate (Marsaglia's polar method; the pair's second value is kept).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        loop {
            let u = 2.0 * self.uniform() - 1.0;
            let v = 2.0 * self.uniform() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let f = (-2.0 * portable_ln(s) / s).sqrt();
                self.spare_normal = Some(v * f);
                return u * f;
            }
        }
    }

    /// Normal deviate with standard deviation `sigma`.
    pub fn gaussian(&mut self, sigma: f64) -> f64 {
        sigma * self.normal()
    }
}

/// Natural logarithm of a positive, finite `x` from IEEE basic operations only.
///
/// `x = m · 2^e` with `m ∈ [√½, √2)`, then `ln m = 2 atanh(s)`, `s = (m − 1)/(m + 1)`,
/// `|s| ≤ 0.172`, by its odd series to s²³ (truncation < 1e-18 relative).
pub fn portable_ln(x: f64) -> f64 {
    debug_assert!(x > 0.0 && x.is_finite());
    const LN_2: f64 = std::f64::consts::LN_2;
    let (mut m, mut e) = frexp(x);
    if m < std::f64::consts::FRAC_1_SQRT_2 {
        m *= 2.0;
        e -= 1;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    // Horner on 1 + s²/3 + s⁴/5 + … + s²²/23.
    let mut acc = 0.0;
    for k in (0..12).rev() {
        acc = acc * s2 + 1.0 / (2 * k + 1) as f64;
    }
    2.0 * s * acc + e as f64 * LN_2
}

/// `x = m · 2^e` with `m ∈ [0.5, 1)`, for positive normal or subnormal `x`.
fn frexp(x: f64) -> (f64, i32) {
    let bits = x.to_bits();
    let exp_bits = ((bits >> 52) & 0x7ff) as i32;
    if exp_bits == 0 {
        // Subnormal: scale into the normal range first (exact).
        let (m, e) = frexp(x * (1u64 << 54) as f64);
        return (m, e - 54);
    }
    let m = f64::from_bits((bits & !(0x7ff << 52)) | (1022 << 52));
    (m, exp_bits - 1022)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_reference_values() {
        // Reference outputs of splitmix64 seeded with 1234567 (Vigna's C code).
        let mut sm = SplitMix64::new(1234567);
        assert_eq!(sm.next_u64(), 6457827717110365317);
        assert_eq!(sm.next_u64(), 3203168211198807973);
    }

    #[test]
    fn xoshiro_matches_reference_values() {
        // Reference outputs of xoshiro256** from the state {1, 2, 3, 4}.
        let mut r = Rng { s: [1, 2, 3, 4], spare_normal: None };
        assert_eq!([r.next_u64(), r.next_u64(), r.next_u64()], [11520, 0, 1509978240]);
    }

    #[test]
    fn same_seed_same_stream_different_streams_differ() {
        let mut a = Rng::new(7, 0);
        let mut b = Rng::new(7, 0);
        let mut c = Rng::new(7, 1);
        let xa: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn portable_ln_matches_std_closely() {
        for &x in &[1e-300, 1e-12, 0.1, 0.5, 0.7071, 1.0, 1.5, 2.0, 10.0, 12345.678, 1e300, 5e-324] {
            let got = portable_ln(x);
            let want = x.ln();
            assert!((got - want).abs() <= 4.0 * f64::EPSILON * want.abs().max(1.0), "ln({x}) = {got}, std {want}");
        }
    }

    #[test]
    fn normals_have_unit_moments() {
        let mut r = Rng::new(42, 3);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let within_1sd = xs.iter().filter(|x| x.abs() < 1.0).count() as f64 / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
        assert!((within_1sd - 0.6827).abs() < 0.005, "P(|z|<1) = {within_1sd}");
    }

    #[test]
    fn uniform_is_in_unit_interval_and_bernoulli_rate_holds() {
        let mut r = Rng::new(1, 0);
        let mut hits = 0;
        for _ in 0..100_000 {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            hits += r.bernoulli(0.05) as usize;
        }
        assert!((hits as f64 / 100_000.0 - 0.05).abs() < 0.003, "{hits}");
    }
}
