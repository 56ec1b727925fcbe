//! Criterion bench of the estimator step (to be written).
fn main() {}
