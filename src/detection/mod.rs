//! (detection: to be written.)
