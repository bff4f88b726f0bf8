//! (trajectory: being written.)
