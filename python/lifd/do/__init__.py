"""Do: the policy head (eq. 7-8), the language encoder and the stateful policy for rollouts.

The names below load lazily: :mod:`lifd.model` imports :mod:`lifd.do.policy`, and
:mod:`lifd.do.agent` imports :mod:`lifd.model`, so importing the agent eagerly here would be
circular (and would make ``import lifd.do.policy`` pay for the whole model).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lifd.do.agent import LifdPolicy, PolicyDiagnostics
    from lifd.do.language import LanguageEncoder
    from lifd.do.policy import PolicyHead, PolicyLoss, chunk_loss, make_policy_head, policy_loss

__all__ = [
    "LanguageEncoder",
    "LifdPolicy",
    "PolicyDiagnostics",
    "PolicyHead",
    "PolicyLoss",
    "chunk_loss",
    "make_policy_head",
    "policy_loss",
]

_HOMES = {
    "LifdPolicy": "lifd.do.agent",
    "PolicyDiagnostics": "lifd.do.agent",
    "LanguageEncoder": "lifd.do.language",
    "PolicyHead": "lifd.do.policy",
    "PolicyLoss": "lifd.do.policy",
    "chunk_loss": "lifd.do.policy",
    "make_policy_head": "lifd.do.policy",
    "policy_loss": "lifd.do.policy",
}


def __getattr__(name: str) -> object:
    """Import an exported name from its module on first use."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'lifd.do' has no attribute {name!r}")
    return getattr(importlib.import_module(home), name)
