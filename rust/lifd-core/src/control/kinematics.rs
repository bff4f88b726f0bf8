//! (kinematics: being written.)
