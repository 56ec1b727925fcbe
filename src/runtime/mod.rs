//! (runtime: to be written.)
