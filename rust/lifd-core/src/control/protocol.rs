//! (protocol: being written.)
