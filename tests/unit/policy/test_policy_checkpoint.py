"""A saved tiny model as an evaluation policy and as the frozen SCI teacher (slow: torch)."""

import numpy as np
import pytest
from eval_standins import FakeEnvSpec

from lifd.errors import CheckpointError, ConfigError
from lifd.eval.policies import PolicySpec
from lifd.eval.rollout import run_rollout
from lifd.eval.seeds import EpisodeKey
from lifd.policy.checkpoint import CheckpointTeacher, checkpoint_image_size, load_policy

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch

    from lifd.config import preset
    from lifd.model import LifdModel

    torch.set_num_threads(1)
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("ckpt")
    LifdModel(preset("tiny")).save(folder)
    return folder


def test_checkpoint_policy_and_teacher_give_an_episode_sci(checkpoint):
    from lifd.do.language import LanguageEncoder

    assert checkpoint_image_size(checkpoint) == 112
    policy = load_policy(checkpoint, steps=2, language=LanguageEncoder(backend="hashed"))
    env = FakeEnvSpec(check_step=99, max_steps=12, proprio_dim=13).make("A")
    env.action_low = np.full(7, -10, np.float32)  # the tiny model acts in 7-d
    env.action_high = np.full(7, 10, np.float32)
    teacher = CheckpointTeacher(str(checkpoint))
    views = np.zeros((3, 40, 40, 3), np.uint8)
    assert teacher(views).shape == (16, 64)
    r = run_rollout(env, policy, EpisodeKey("A", 0, 0, 5), teacher=teacher)
    assert r.steps == 12
    assert r.c is not None
    assert r.c.shape == (12,)
    assert r.sci is not None
    assert 0.0 <= r.sci <= 2.0


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint folder"):
        load_policy(tmp_path / "missing")
    with pytest.raises(CheckpointError, match="not a LIFD model folder"):
        load_policy(tmp_path)
    with pytest.raises(ConfigError, match="neither a baseline"):
        PolicySpec(str(tmp_path / "missing")).check()
