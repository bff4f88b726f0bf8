"""``lifd eval`` evaluates a checkpoint where and how it was trained, unless told otherwise."""

from __future__ import annotations

import pytest
import torch

from lifd.cli.eval_cmd import parse_methods, run_settings
from lifd.cli.main import build_parser
from lifd.config import apply_overrides, preset
from lifd.model import LifdModel
from lifd.policy.trained import TrainedWith
from lifd.train.fixture import SMALL_OVERRIDES


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    torch.manual_seed(0)
    model = LifdModel(apply_overrides(preset("tiny"), list(SMALL_OVERRIDES)))
    root = tmp_path_factory.mktemp("eval-defaults")
    trained = TrainedWith(
        scene_steps=3,
        cfg_weight=0.5,
        scene="plain",
        suite="ur5e",
        resolution=(40, 30),
        view_resolution=(24, 24),
    )
    model.save(root / "old")
    model.save(root / "new", trained_with=trained.to_dict())
    return root / "old", root / "new"


def _settings(tmp_path, *argv):
    args = build_parser().parse_args(
        [
            "eval",
            "--tasks",
            "OM",
            "--seeds",
            "1",
            "--rollouts",
            "1",
            "--no-record",
            "--videos",
            "0",
            "--baselines",
            "none",
            "--out",
            str(tmp_path / "out"),
            *argv,
        ]
    )
    methods = parse_methods(args)
    return methods, run_settings(args, methods)


def test_eval_picks_the_training_scene_and_sizes_and_says_so(tmp_path, folders, capsys):
    _, new = folders
    methods, settings = _settings(tmp_path, "--policy", str(new))
    assert settings.env.scene == "plain"
    assert settings.env.resolution == (40, 30)
    assert settings.env.view_resolution == (24, 24)
    assert methods["new"].steps is None  # the policy's default: its training J
    out = capsys.readouterr().out
    assert "policy new: J = 3 (as trained), w = 0.5 (as trained)" in out
    assert "scene plain (as trained), images 40x30 (as trained)" in out


def test_an_explicit_scene_size_j_and_w_win(tmp_path, folders):
    _, new = folders
    methods, settings = _settings(
        tmp_path,
        *("--policy", str(new), "--scene", "full", "--resolution", "28"),
        *("--steps", "5", "--cfg-weight", "0"),
    )
    assert settings.env.scene == "full"
    assert settings.env.resolution == (28, 28)
    assert (methods["new"].steps, methods["new"].cfg_weight) == (5, 0.0)


def test_old_model_folders_keep_today_s_defaults(tmp_path, folders, capsys):
    old, _ = folders
    _, settings = _settings(tmp_path, "--policy", str(old))
    assert settings.env.scene == "full"
    assert settings.env.resolution == (28, 28)  # the encoder's input
    out = capsys.readouterr().out
    assert "records no training settings" in out
    assert "records no training scene" in out
