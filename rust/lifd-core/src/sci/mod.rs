//! The Scene Contradiction Index (paper eq. 19, `docs/design.md` §4).
//!
//! `c_t = (1/M) Σ_m cos(ŝ_{t,Π_t(m)}, s*_{t,m})` with `Π_t` the assignment of teacher tokens to
//! generated tokens that minimises the total cosine distance, and `SCI = 1 − mean_{t ≥ W} c_t`
//! (0-based steps; the paper's 1-based `t = W+1..H`).
//!
//! * [`lsap`]: exact rectangular linear sum assignment (shortest augmenting path).
//! * [`cosine`]: per-step matched cosine over whole episodes, threaded over steps.
//! * [`index`]: SCI, stepwise SCI, the ROI-mask summaries and the task aggregation.

pub mod cosine;
pub mod index;
pub mod kernels;
pub mod lsap;
pub mod prefix;
