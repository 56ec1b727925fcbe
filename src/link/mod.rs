//! (link: to be written.)
