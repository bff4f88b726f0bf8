"""The ridge probe of `lifd.eval.probes` and the ``lifd diagnose probe`` argument checks."""

import numpy as np
import pytest

from lifd.cli.main import main
from lifd.errors import InvalidInputError
from lifd.eval.probes import ridge_cv_errors


def _data(e=60, f=40, noise=0.01, seed=0):
    rng = np.random.default_rng(seed)
    y = rng.normal(size=(e, 2))
    mix = rng.normal(size=(2, f))
    x = y @ mix + noise * rng.normal(size=(e, f)) + 5.0  # an offset the standardisation removes
    return x, y


def test_probe_recovers_a_linear_code_and_beats_the_mean():
    x, y = _data()
    probe, mean = ridge_cv_errors(x, y, folds=5, alpha=1e-3)
    assert probe.shape == mean.shape == y.shape
    assert probe.mean() < 0.05 * mean.mean()


def test_probe_of_unrelated_features_is_no_better_than_the_mean():
    _, y = _data()
    x = np.random.default_rng(1).normal(size=(60, 40))
    probe, mean = ridge_cv_errors(x, y, folds=5, alpha=1.0)
    assert probe.mean() > 0.9 * mean.mean()


def test_mean_predictor_is_the_training_folds_mean():
    y = np.array([[0.0, 0.0], [1.0, 2.0]])
    x = np.array([[1.0], [2.0]])
    _, mean = ridge_cv_errors(x, y, folds=2)
    # Two episodes, two folds: each is predicted by the other one.
    np.testing.assert_allclose(mean, [[1.0, 2.0], [1.0, 2.0]])


def test_dual_and_primal_solutions_agree():
    # F > n_train takes the dual path; the same rows padded with constant columns take it too,
    # while the first F columns alone (F < n_train) take the primal path: constant columns are
    # ignored, so the answers must match.
    x, y = _data(e=30, f=10)
    wide = np.concatenate([x, np.ones((30, 40))], axis=1)
    narrow, _ = ridge_cv_errors(x, y, folds=3, alpha=0.5)
    padded, _ = ridge_cv_errors(wide, y, folds=3, alpha=0.5)
    np.testing.assert_allclose(narrow, padded, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(
    ("x", "y", "kw", "match"),
    [
        (np.ones((4, 3)), np.ones((5, 2)), {}, "same E"),
        (np.ones((4, 3)), np.ones((4,)), {}, "targets"),
        (np.full((4, 3), np.nan), np.ones((4, 2)), {}, "finite"),
        (np.ones((4, 3)), np.ones((4, 2)), {"folds": 1}, "folds"),
        (np.ones((4, 3)), np.ones((4, 2)), {"folds": 5}, "folds"),
        (np.ones((4, 3)), np.ones((4, 2)), {"folds": True}, "folds"),
        (np.ones((4, 3)), np.ones((4, 2)), {"folds": 2, "alpha": 0.0}, "alpha"),
    ],
)
def test_bad_probe_input_is_named(x, y, kw, match):
    with pytest.raises(InvalidInputError, match=match):
        ridge_cv_errors(x, y, **kw)


def test_cli_probe_needs_one_checkpoint_and_a_store(tmp_path, capsys):
    assert main(["diagnose", "probe", "--policy", "expert", "--store", str(tmp_path)]) != 0
    assert "exactly one checkpoint" in capsys.readouterr().err
    model = tmp_path / "model"
    model.mkdir()
    assert main(["diagnose", "probe", "--policy", str(model), "--out", str(tmp_path)]) != 0
    assert "needs --store" in capsys.readouterr().err
