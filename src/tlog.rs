//! (tlog: to be written.)
