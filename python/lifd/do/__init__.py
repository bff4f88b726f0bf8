"""Do: the policy head (eq. 7-8), the language encoder ``e_L`` and the action coding.

* `policy`: ``pi_psi`` over ``[vec Z_t; norm(P_t); e_L]``, its loss and action chunks;
* `language`: the frozen instruction encoder and its embedding cache;
* `actions`: a checkpoint's action coding (TCP-relative position, gripper levels).

The stateful policy that runs the whole pipeline step by step is `lifd.policy.agent.LifdPolicy`.
"""
