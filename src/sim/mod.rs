//! (sim: to be written.)
