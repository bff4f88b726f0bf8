"""Bad files and paths on the command line: ``lifd X: error: ...`` and exit 2, no traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from lifd.cli.main import main
from lifd.errors import CameraError


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.startswith(f"lifd {argv[0]}: error: "), err
    return err


# --- train: weights files ---


def _teacher_argv(tmp_path: Path, encoder: Path) -> list[str]:
    return ["train", "teacher", "--preset", "tiny", "--encoder", str(encoder), "--out",
            str(tmp_path / "run"), "--steps", "1", "--quiet"]  # fmt: skip


def test_train_teacher_with_a_missing_encoder(tmp_path, capsys) -> None:
    err = _error(capsys, _teacher_argv(tmp_path, tmp_path / "nope.safetensors"))
    assert "nope.safetensors" in err
    assert "no such file" in err


def test_train_teacher_with_a_garbage_encoder(tmp_path, capsys) -> None:
    path = tmp_path / "garbage.safetensors"
    path.write_bytes(b"this is not a safetensors file at all")
    err = _error(capsys, _teacher_argv(tmp_path, path))
    assert "garbage.safetensors" in err
    assert "safetensors" in err


def test_train_teacher_with_a_mismatched_encoder(tmp_path, capsys) -> None:
    path = tmp_path / "other.safetensors"
    save_file({"something.else": torch.zeros(3)}, path)
    err = _error(capsys, _teacher_argv(tmp_path, path))
    assert "other.safetensors" in err
    assert "does not fit" in err
    assert len(err) < 2_000


def test_train_imagine_with_a_garbage_teacher(tmp_path, capsys) -> None:
    store = tmp_path / "store"
    store.mkdir()
    path = tmp_path / "teacher.safetensors"
    path.write_bytes(b"\x00" * 64)
    argv = ["train", "imagine", "--preset", "tiny", "--store", str(store), "--teacher",
            str(path), "--out", str(tmp_path / "run"), "--quiet", "--from-scratch"]  # fmt: skip
    err = _error(capsys, argv)
    assert "--teacher" in err
    assert "teacher.safetensors" in err


@pytest.mark.parametrize(
    ("stage", "missing", "make"),
    [
        ("imagine", "runs/look-tiny/encoder.safetensors", "lifd train look"),
        ("policy", "runs/look-tiny/encoder.safetensors", "lifd train look"),
        ("joint", "runs/look-tiny/encoder.safetensors", "lifd train look"),
    ],
)
def test_store_stages_refuse_missing_upstream_parts(
    tmp_path, capsys, monkeypatch, stage, missing, make
):
    monkeypatch.chdir(tmp_path)  # no runs/ folder here
    store = tmp_path / "store"
    store.mkdir()
    argv = ["train", stage, "--preset", "tiny", "--store", str(store), "--quiet"]
    argv += ["--set", "policy.gripper_levels=[0.0,1.0]"]  # no look into the (empty) store
    err = _error(capsys, argv)
    assert missing in err
    assert make in err
    assert "--from-scratch" in err


def test_missing_teacher_and_imagine_are_named_with_their_commands(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "store"
    store.mkdir()
    encoder = tmp_path / "runs" / "look-tiny" / "encoder.safetensors"
    encoder.parent.mkdir(parents=True)
    encoder.write_bytes(b"")  # found (it is checked for fit after the lookup)
    argv = ["train", "policy", "--preset", "tiny", "--store", str(store), "--quiet"]
    argv += ["--encoder", str(encoder), "--set", "policy.gripper_levels=[0.0,1.0]"]
    monkeypatch.setattr("lifd.cli.train_cmd.check_weights", lambda *a: None)
    err = _error(capsys, argv)
    assert "runs/teacher-tiny/teacher.safetensors" in err
    assert "lifd train teacher" in err


# --- output paths that cannot be created ---


def test_data_generate_out_below_a_file(tmp_path, capsys) -> None:
    (tmp_path / "FILE").write_text("x")
    out = tmp_path / "FILE" / "sub"
    argv = ["data", "generate", "--tasks", "OM", "--demos", "1", "--out", str(out), "--quiet"]
    err = _error(capsys, argv)
    assert "not a folder" in err


@pytest.fixture
def no_camera(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Record every camera opened (and refuse it): a bad flag must fail before the camera."""
    import lifd.deploy.runner as runner

    opened: list[str] = []

    def refuse(spec: str) -> None:
        opened.append(spec)
        raise CameraError(f"camera {spec} opened")

    monkeypatch.setattr(runner, "open_camera", refuse)
    return opened


def test_deploy_out_a_file(tmp_path, capsys, no_camera) -> None:
    (tmp_path / "FILE").write_text("x")
    err = _error(capsys, ["deploy", "--policy", "hold", "--out", str(tmp_path / "FILE")])
    assert "not a folder" in err
    assert no_camera == []


@pytest.mark.parametrize("frequency", ["0", "-5", "nan", "inf", "1e9", "2"])
def test_deploy_frequency_is_checked_before_the_camera(tmp_path, capsys, no_camera, frequency):
    argv = ["deploy", "--policy", "hold", "--frequency", frequency, "--out", str(tmp_path / "o")]
    err = _error(capsys, argv)
    assert "--frequency" in err
    assert no_camera == []


def test_deploy_policy_is_checked_before_the_camera(tmp_path, capsys, no_camera) -> None:
    argv = ["deploy", "--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]
    err = _error(capsys, argv)
    assert "--policy" in err
    assert no_camera == []


def test_sci_json_into_a_missing_folder(tmp_path, capsys) -> None:
    g = np.ones((12, 3, 4), dtype=np.float32)
    np.save(tmp_path / "g.npy", g)
    np.save(tmp_path / "t.npy", g)
    target = tmp_path / "missing" / "sci.json"
    argv = ["sci", str(tmp_path / "g.npy"), str(tmp_path / "t.npy"), "--json", str(target)]
    err = _error(capsys, argv)
    assert "missing" in err


def test_config_save_into_a_missing_folder_names_the_file(tmp_path, capsys) -> None:
    target = tmp_path / "missing" / "cfg.yaml"
    err = _error(capsys, ["config", "save", str(target)])
    assert str(target) in err
    assert ".tmp" not in err


# --- lifd sci inputs ---


def test_sci_with_zero_episodes_is_an_error(tmp_path, capsys) -> None:
    empty = np.ones((0, 12, 3, 4), dtype=np.float32)
    np.save(tmp_path / "g.npy", empty)
    np.save(tmp_path / "t.npy", empty)
    err = _error(capsys, ["sci", str(tmp_path / "g.npy"), str(tmp_path / "t.npy")])
    assert "no episodes" in err
    assert "nan" not in err


def test_sci_text_file_is_not_called_pickled(tmp_path, capsys) -> None:
    (tmp_path / "g.npy").write_text("hello, I am text\n")
    np.save(tmp_path / "t.npy", np.ones((12, 3, 4), dtype=np.float32))
    err = _error(capsys, ["sci", str(tmp_path / "g.npy"), str(tmp_path / "t.npy")])
    assert "not a .npy file" in err
    assert "pickle" not in err


# --- eval ---


def test_failed_eval_leaves_no_empty_output_folder(tmp_path, capsys) -> None:
    out = tmp_path / "eval-out"
    _error(capsys, ["eval", "--tasks", "OM,XX", "--out", str(out), "--quiet"])
    assert not out.exists()


def test_failed_eval_keeps_an_existing_output_folder(tmp_path, capsys) -> None:
    out = tmp_path / "eval-out"
    out.mkdir()
    _error(capsys, ["eval", "--tasks", "OM,XX", "--out", str(out), "--quiet"])
    assert out.is_dir()


def test_failed_diagnose_leaves_no_empty_output_folder(tmp_path, capsys) -> None:
    out = tmp_path / "diagnose-out"
    _error(capsys, ["diagnose", "occlusion", "--tasks", "OM,XX", "--out", str(out), "--quiet"])
    assert not out.exists()
