//! (estimator: to be written.)
