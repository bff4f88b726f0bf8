"""A model acts with what its policy was trained with, unless told otherwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lifd.config import apply_overrides, preset
from lifd.do.language import LanguageEncoder
from lifd.model import LifdModel
from lifd.policy.checkpoint import load_policy
from lifd.policy.trained import TrainedWith, read_trained_with
from lifd.train.fixture import SMALL_OVERRIDES

TRAINED = TrainedWith(
    scene_steps=3, cfg_weight=0.5, scene="plain", suite="ur5e", resolution=(40, 30)
)


@pytest.fixture(scope="module")
def cfg():
    return apply_overrides(preset("tiny"), list(SMALL_OVERRIDES))


@pytest.fixture(scope="module")
def folders(tmp_path_factory, cfg):
    torch.manual_seed(0)
    model = LifdModel(cfg)
    root = tmp_path_factory.mktemp("trained")
    model.save(root / "old")  # a folder from before trained_with
    model.save(root / "new", trained_with=TRAINED.to_dict())
    return root / "old", root / "new"


def _policy(cfg, folder, **kw):
    return load_policy(folder, language=LanguageEncoder(cfg.policy, backend="hashed"), **kw)


def test_the_record_round_trips_and_old_folders_have_none(folders):
    old, new = folders
    assert read_trained_with(new) == TRAINED
    assert read_trained_with(old) is None
    assert LifdModel.load(new).trained_with == TRAINED.to_dict()


def test_a_model_acts_with_its_training_j_and_w_by_default(cfg, folders):
    old, new = folders
    assert cfg.imagine.euler_steps != TRAINED.scene_steps
    policy = _policy(cfg, new)
    assert (policy.steps, policy.cfg_weight) == (3, 0.5)
    assert policy.settings() == "J = 3 (as trained), w = 0.5 (as trained)"
    legacy = _policy(cfg, old)
    assert (legacy.steps, legacy.cfg_weight) == (cfg.imagine.euler_steps, cfg.guidance_weight)
    assert "records no training settings" in legacy.settings()
    obs = {
        "rgb": np.full((28, 28, 3), 90, np.uint8),
        "proprio": np.zeros(cfg.policy.proprio_dim, np.float32),
        "instruction": "open the drawer",
    }
    default = policy.act(obs)
    explicit = _policy(cfg, old, steps=3, cfg_weight=0.5).act(obs)
    np.testing.assert_array_equal(default, explicit)  # the same J and w act the same


def test_an_explicit_j_or_w_wins(cfg, folders):
    _, new = folders
    policy = _policy(cfg, new, steps=7, cfg_weight=0.0)
    assert (policy.steps, policy.cfg_weight) == (7, 0.0)
    assert policy.settings() == "J = 7 (given), w = 0 (given)"
    policy.steps = None
    assert policy.steps == 3
