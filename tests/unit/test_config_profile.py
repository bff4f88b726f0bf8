"""The ``paper_exact`` profile switches every addition of ours off; the defaults stay."""

from __future__ import annotations

import pytest
import torch

from lifd.config import PAPER_EXACT, apply_overrides, preset, profile
from lifd.errors import ConfigError
from lifd.train.fixture import SMALL_OVERRIDES


def test_paper_exact_turns_every_addition_off_and_changes_no_default():
    tiny = preset("tiny")
    exact = profile("paper_exact")
    assert (tiny.policy.chunk, exact.policy.chunk) == (8, 1)
    assert tiny.policy.gripper_head
    assert not exact.policy.gripper_head
    assert (tiny.focus.reconstruction_weight, exact.focus.reconstruction_weight) == (1.0, 0.0)
    assert tiny.train.standardize_tokens
    assert not exact.train.standardize_tokens
    assert exact.train.occluded_copies == 0
    assert tiny.imagine.position_scale > 0
    assert exact.imagine.position_scale == 0
    assert tiny.teacher.key_position_scale > 0
    assert exact.teacher.key_position_scale == 0
    assert exact.imagine.flow_draws == 1
    assert apply_overrides(tiny, list(PAPER_EXACT)) == exact
    assert profile("paper_exact", preset("base")).name == "base"
    with pytest.raises(ConfigError, match="paper_exact"):
        profile("nope")


def test_without_token_standardisation_the_statistics_stay_the_identity():
    from lifd.imagine.model import Imagine
    from lifd.train.statistics import set_imagine_statistics

    cfg = apply_overrides(preset("tiny"), [*SMALL_OVERRIDES, "train.standardize_tokens=false"])
    imagine = Imagine(cfg)

    class Data:
        targets = None

        def train_lst(self):
            return torch.randn(8, cfg.num_tokens, cfg.d) * 3 + 1

    set_imagine_statistics(imagine, Data())  # type: ignore[arg-type]
    assert torch.equal(imagine.lst_mean, torch.zeros_like(imagine.lst_mean))
    assert torch.equal(imagine.lst_std, torch.ones_like(imagine.lst_std))
