//! (connection: being written; only the clock helpers so far.)

/// Companion wall clock: microseconds since the UNIX epoch (0 if the clock is before 1970).
pub fn unix_now_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

/// Companion wall clock: seconds since the UNIX epoch.
pub fn unix_now_s() -> f64 {
    unix_now_us() as f64 * 1e-6
}
