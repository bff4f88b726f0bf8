"""Closed-loop evaluation and diagnostics (paper section IV and appendix B, DESIGN.md s. 4, 6).

- :mod:`lifd.eval.seeds`: matched episodes, reset seed = f(base seed, task, rollout index);
- :mod:`lifd.eval.envs`: the environment side (:class:`~lifd.eval.envs.EvalEnv`, any suite);
- :mod:`lifd.eval.policies`: the :class:`~lifd.eval.policies.Policy` protocol, the scripted
  expert and the trivially bad baselines (hold still, random actions);
- :mod:`lifd.eval.rollout`: one episode with its perturbations and SCI inputs;
- :mod:`lifd.eval.runner`: many episodes in worker processes, recorded (store, MP4 videos);
- :mod:`lifd.eval.stats` / :mod:`lifd.eval.report`: mean ± SE, JSON and Markdown;
- :mod:`lifd.eval.diagnostics`, :mod:`lifd.eval.roi`, :mod:`lifd.eval.latency`: SCI,
  occlusion sweep, memory zeroing, ROI mask, ablations / Staged vs Joint, latency;
- :mod:`lifd.eval.checkpoint`: trained model folders as policies and as the frozen teacher.

The command line is ``lifd eval`` and ``lifd diagnose``.
"""
