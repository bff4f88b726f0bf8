//! The real-time control path to a `UR5e`: the RTDE wire protocol and recipes, `UR5e`
//! kinematics, and jerk-limited trajectory streaming.

pub mod kinematics;
pub mod protocol;
pub mod recipe;
pub mod trajectory;
