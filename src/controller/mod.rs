//! (controller: to be written.)
