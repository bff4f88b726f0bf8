//! The real-time control path to a `UR5e`: the RTDE wire protocol, recipes and session, `UR5e`
//! kinematics, jerk-limited trajectory streaming, our `URScript` servo program and the
//! real-time loop that drives it.

pub mod kinematics;
pub mod looper;
pub mod protocol;
pub mod recipe;
pub mod script;
pub mod session;
pub mod trajectory;
