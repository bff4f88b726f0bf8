"""Policies: what ``lifd eval`` and ``lifd deploy`` run, behind one ``reset`` / ``act`` protocol.

* `protocol`: the `Policy` protocol, its observation and action, `scene_tokens`;
* `agent`: `LifdPolicy`, the stateful LIFD policy around a `lifd.model.LifdModel`
  (memory across calls, J and w live, action chunks with temporal ensembling);
* `checkpoint`: model folders as policies (`load_policy`) and as the frozen SCI teacher;
* `baselines`: hold, uniform random and the scripted expert.

It sits above the model and the four stages, and below training, evaluation and deployment.
"""
