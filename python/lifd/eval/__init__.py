"""Closed-loop evaluation and diagnostics (paper section IV and appendix B; docs/design.md).

- :mod:`lifd.eval.seeds`: matched episodes, reset seed = f(base seed, task, rollout index);
- :mod:`lifd.eval.envs`: the environment side (:class:`~lifd.eval.envs.EvalEnv`, any suite);
- :mod:`lifd.eval.policies`: the policies by name (baselines of `lifd.policy.baselines`, or a
  checkpoint folder) as picklable per-environment factories;
- :mod:`lifd.eval.rollout`: one episode with its perturbations and SCI inputs;
- :mod:`lifd.eval.runner`: many episodes in worker processes, recorded (store, MP4 videos);
- :mod:`lifd.eval.stats` / :mod:`lifd.eval.report`: mean ± SE, JSON and Markdown;
- :mod:`lifd.eval.diagnostics`, :mod:`lifd.eval.roi`, :mod:`lifd.eval.latency`: SCI,
  occlusion sweep, memory zeroing, ROI mask, ablations / Staged vs Joint, latency;

The command line is ``lifd eval`` and ``lifd diagnose``.
"""
