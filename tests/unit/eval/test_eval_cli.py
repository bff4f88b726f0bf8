import pytest

from lifd.cli.main import main


def test_eval_and_diagnose_are_registered(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "eval" in out
    assert "diagnose" in out


def test_eval_names_a_missing_checkpoint(tmp_path, capsys):
    missing = tmp_path / "nowhere"
    assert main(["eval", "--policy", str(missing), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "neither a baseline" in err
    assert str(missing) in err


@pytest.mark.slow  # imports torch and the model (seconds)
def test_eval_rejects_a_folder_that_is_not_a_model(tmp_path, capsys):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / "model.safetensors").write_bytes(b"junk")
    assert main(["eval", "--policy", str(folder), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "not a LIFD model folder" in capsys.readouterr().err


def test_eval_rejects_an_unknown_task_and_bad_counts(tmp_path, capsys):
    out = str(tmp_path / "o")
    assert main(["eval", "--tasks", "OM,XX", "--out", out]) == 2
    assert "XX" in capsys.readouterr().err
    assert main(["eval", "--rollouts", "0", "--out", out]) == 2
    assert "--rollouts" in capsys.readouterr().err


def test_diagnose_sci_without_a_teacher_says_what_is_missing(tmp_path, capsys):
    assert main(["diagnose", "sci", "--policy", "expert", "--out", str(tmp_path)]) == 2
    assert "teacher" in capsys.readouterr().err


def test_diagnose_memory_needs_a_policy_with_memory(tmp_path, capsys):
    args = ["diagnose", "memory", "--policy", "hold", "--seeds", "1", "--rollouts", "1"]
    assert main([*args, "--out", str(tmp_path), "--no-record", "--videos", "0", "--quiet"]) == 2
    assert "zero_memory" in capsys.readouterr().err


def test_diagnose_ablation_names_an_unknown_control(tmp_path, capsys):
    args = ["diagnose", "ablation", "--policy", "hold,random", "--control", "full"]
    assert main([*args, "--out", str(tmp_path)]) == 2
    assert "--control 'full'" in capsys.readouterr().err
