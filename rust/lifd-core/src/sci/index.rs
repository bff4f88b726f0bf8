//! The paper's summaries of matched cosines: SCI with warm-up, stepwise SCI, the ROI-mask
//! contradiction increase and recovery (appendix B), and the task-balanced mean.

use ndarray::ArrayView1;

use crate::{InputError, Result};

/// The paper's warm-up: steps before `W` are left out of the SCI.
pub const DEFAULT_WARMUP: usize = 10;

/// `SCI = 1 − (1/(H−W)) Σ_{t=W}^{H−1} c_t` over one episode's matched cosines `c: (H,)`
/// (0-based steps; the paper writes `t = W+1..H`).
///
/// # Errors
/// [`InputError::InvalidArgument`] when `H <= W` (nothing left after the warm-up) or a `c_t` is not
/// finite.
pub fn sci(c: ArrayView1<'_, f64>, warmup: usize) -> Result<f64> {
    let h = c.len();
    if h <= warmup {
        return Err(InputError::InvalidArgument(format!(
            "an episode of H = {h} steps leaves no step after the warm-up W = {warmup}; \
             SCI needs H > W"
        ))
        .into());
    }
    check_finite(c, "c")?;
    let tail = c.slice(ndarray::s![warmup..]);
    Ok(1.0 - tail.sum() / tail.len() as f64)
}

fn check_finite(x: ArrayView1<'_, f64>, name: &str) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(t) => Err(InputError::NonFinite {
            name: name.into(),
            location: format!("step {t}"),
        }
        .into()),
        None => Ok(()),
    }
}

/// Which steps the ROI-mask summary reads (appendix B); [`Default`] is the paper's protocol.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskProtocol {
    /// Steps averaged into `SCI_pre`: `{0, 4, 8}`.
    pub pre: Vec<usize>,
    /// Steps averaged into the masked level: `{12, 16, 20, 24}`.
    pub mask: Vec<usize>,
    /// The last masked step; recovery is searched after it: `24`.
    pub release: usize,
    /// Recovered once `SCI_t <= tolerance · SCI_pre`: `1.2`.
    pub tolerance: f64,
}

impl Default for MaskProtocol {
    fn default() -> Self {
        Self {
            pre: vec![0, 4, 8],
            mask: vec![12, 16, 20, 24],
            release: 24,
            tolerance: 1.2,
        }
    }
}

/// The ROI-mask summaries of one stepwise-SCI curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskSummary {
    /// Mean `SCI_t` over the pre-mask steps.
    pub sci_pre: f64,
    /// Mean `SCI_t` over the masked steps minus `sci_pre`.
    pub delta_mask: f64,
    /// First step after `release` with `SCI_t <= tolerance · SCI_pre`; `None` if none is.
    pub recovery_step: Option<usize>,
    /// `recovery_step − release`.
    pub t_rec: Option<usize>,
}

/// `SCI_pre`, `ΔSCI_mask`, the recovery step and `T_rec` of a stepwise curve `sci_t: (H,)`,
/// `SCI_t = 1 − c_t`.
///
/// # Errors
/// [`InputError::InvalidArgument`] for an empty step set, a step at or past `H`, a tolerance that
/// is not a positive finite number, or a non-finite `SCI_t`.
pub fn mask_summary(sci_t: ArrayView1<'_, f64>, protocol: &MaskProtocol) -> Result<MaskSummary> {
    let h = sci_t.len();
    check_finite(sci_t, "stepwise SCI")?;
    if !(protocol.tolerance.is_finite() && protocol.tolerance > 0.0) {
        return Err(InputError::InvalidArgument(format!(
            "recovery tolerance must be a positive finite number, got {}",
            protocol.tolerance
        ))
        .into());
    }
    let mean_at = |steps: &[usize], what: &str| -> Result<f64> {
        if steps.is_empty() {
            return Err(
                InputError::InvalidArgument(format!("the {what} step set is empty")).into(),
            );
        }
        if let Some(&t) = steps.iter().find(|&&t| t >= h) {
            return Err(InputError::InvalidArgument(format!(
                "{what} step {t} is outside an episode of H = {h} steps"
            ))
            .into());
        }
        Ok(steps.iter().map(|&t| sci_t[t]).sum::<f64>() / steps.len() as f64)
    };
    let sci_pre = mean_at(&protocol.pre, "pre-mask")?;
    let masked = mean_at(&protocol.mask, "mask")?;
    if protocol.release >= h {
        return Err(InputError::InvalidArgument(format!(
            "release step {} is outside an episode of H = {h} steps",
            protocol.release
        ))
        .into());
    }
    let threshold = protocol.tolerance * sci_pre;
    let recovery_step = (protocol.release + 1..h).find(|&t| sci_t[t] <= threshold);
    Ok(MaskSummary {
        sci_pre,
        delta_mask: masked - sci_pre,
        recovery_step,
        t_rec: recovery_step.map(|t| t - protocol.release),
    })
}

/// A task-balanced mean: each task's values averaged, then the task means averaged equally.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskMean {
    /// The mean of the task means.
    pub overall: f64,
    /// `(task, mean, count)` in order of first appearance.
    pub per_task: Vec<(String, f64, usize)>,
}

/// Averages `values[i]` within each task `tasks[i]`, then equally across tasks, the paper's
/// aggregation of rollout SCI ("within each task, then equally across tasks").
///
/// # Errors
/// [`InputError::Shape`] when the lengths differ, [`InputError::Empty`] for no values,
/// [`InputError::NonFinite`] for a NaN or infinite value.
pub fn task_mean<S: AsRef<str>>(values: &[f64], tasks: &[S]) -> Result<TaskMean> {
    if values.len() != tasks.len() {
        return Err(InputError::Shape(format!(
            "got {} values but {} task labels; give one label per value",
            values.len(),
            tasks.len()
        ))
        .into());
    }
    if values.is_empty() {
        return Err(InputError::Empty {
            name: "values".into(),
            shape: vec![0],
        }
        .into());
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(InputError::NonFinite {
            name: "values".into(),
            location: format!("index {i}"),
        }
        .into());
    }
    let mut per_task: Vec<(String, f64, usize)> = Vec::new();
    for (&v, task) in values.iter().zip(tasks) {
        let task = task.as_ref();
        match per_task.iter_mut().find(|entry| entry.0 == task) {
            Some(entry) => {
                entry.1 += v;
                entry.2 += 1;
            }
            None => per_task.push((task.to_owned(), v, 1)),
        }
    }
    for entry in &mut per_task {
        entry.1 /= entry.2 as f64;
    }
    let overall = per_task.iter().map(|e| e.1).sum::<f64>() / per_task.len() as f64;
    Ok(TaskMean { overall, per_task })
}

#[cfg(test)]
mod tests {
    use ndarray::{array, Array1};

    use super::*;

    #[test]
    fn sci_skips_the_warm_up() {
        let mut c = Array1::from_elem(12, 0.0);
        c.slice_mut(ndarray::s![10..]).fill(0.75);
        assert!((sci(c.view(), 10).unwrap() - 0.25).abs() < 1e-15);
        assert!((sci(c.view(), 0).unwrap() - (1.0 - 1.5 / 12.0)).abs() < 1e-15);
    }

    #[test]
    fn sci_needs_steps_after_the_warm_up() {
        let c = Array1::from_elem(10, 0.5);
        let err = sci(c.view(), 10).unwrap_err();
        assert!(err.to_string().contains("H = 10"), "{err}");
    }

    #[test]
    fn mask_summary_follows_the_protocol() {
        let mut s = Array1::from_elem(40, 0.5);
        for t in [0, 4, 8] {
            s[t] = 0.1;
        }
        for t in [12, 16, 20, 24] {
            s[t] = 0.3;
        }
        s[29] = 0.12; // first post-release step within 1.2 * 0.1
        let m = mask_summary(s.view(), &MaskProtocol::default()).unwrap();
        assert!((m.sci_pre - 0.1).abs() < 1e-15);
        assert!((m.delta_mask - 0.2).abs() < 1e-15);
        assert_eq!(m.recovery_step, Some(29));
        assert_eq!(m.t_rec, Some(5));
        s[29] = 0.5;
        let m = mask_summary(s.view(), &MaskProtocol::default()).unwrap();
        assert_eq!(m.recovery_step, None);
    }

    #[test]
    fn mask_summary_rejects_steps_outside_the_episode() {
        let s = Array1::from_elem(20, 0.5);
        let err = mask_summary(s.view(), &MaskProtocol::default()).unwrap_err();
        assert!(err.to_string().contains("step 20"), "{err}");
    }

    #[test]
    fn task_mean_weights_tasks_equally() {
        let t = task_mean(&[1.0, 1.0, 1.0, 0.0], &["a", "a", "a", "b"]).unwrap();
        assert!((t.overall - 0.5).abs() < 1e-15);
        assert_eq!(t.per_task[0], ("a".to_owned(), 1.0, 3));
        assert!(task_mean(&[1.0], &["a", "b"]).is_err());
        assert!(task_mean::<&str>(&[], &[]).is_err());
        assert!(task_mean(&[f64::NAN], &["a"]).is_err());
        let _ = array![0.0];
    }
}
