"""`lifd deploy` refuses bad input before anything moves: flags, cameras, checkpoints, baselines."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from lifd.cli.main import main
from lifd.deploy.camera import fit_image, open_camera
from lifd.deploy.policies import build_policy, check_checkpoint
from lifd.deploy.runner import DeployConfig
from lifd.errors import CameraError, CheckpointError, ConfigError
from lifd.model import CHECKPOINT_FORMAT, CHECKPOINT_RECORD  # torch: paid at collection
from lifd.policy.baselines import HoldPolicy


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize(
    ("changes", "flag"),
    [
        ({"rate": 30.0}, "--rate"),
        ({"rate": 4.0}, "--rate"),
        ({"episodes": 0}, "--episodes"),
        ({"max_steps": 0}, "--max-steps"),
        ({"seed": -1}, "--seed"),
        ({"action_offset": -1}, "--action-offset"),
        ({"exec_latency": 0.2}, "--exec-latency"),
        ({"silence_fault": 1.0}, "--silence-fault"),
    ],
)
def test_config_names_the_bad_flag(changes, flag):
    with pytest.raises(ConfigError, match=flag):
        DeployConfig(policy="hold", **changes)


@pytest.mark.parametrize("spec", ["sim://nohost", "sim://:12", "webcam", "opencv:"])
def test_camera_spec_forms(spec):
    with pytest.raises(ConfigError, match="--camera"):
        open_camera(spec)


def test_a_missing_camera_is_named():
    port = free_port()
    with pytest.raises(CameraError, match=f"sim://127.0.0.1:{port}.*cannot connect"):
        open_camera(f"sim://127.0.0.1:{port}", timeout=1.0)
    with pytest.raises(CameraError, match=r"opencv:/no/such/video\.mp4"):
        open_camera("opencv:/no/such/video.mp4")


def test_cli_reports_a_missing_camera_with_exit_code_2(tmp_path, capsys):
    port = free_port()
    code = main(
        [
            "deploy",
            "--policy",
            "hold",
            "--camera",
            f"sim://127.0.0.1:{port}",
            "--quiet",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 2
    assert "cannot connect" in capsys.readouterr().err
    assert not (tmp_path / "out" / "episodes").exists()


def test_cli_rejects_a_bad_resolution(capsys):
    assert main(["deploy", "--policy", "hold", "--resolution", "12x9000"]) == 2
    assert "--resolution" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["expert", "random"])
def test_sim_only_baselines_need_the_simulator(name):
    with pytest.raises(ConfigError, match="sim://"):
        build_policy(name, simulated=False)


def test_hold_holds_the_first_pose():
    p = HoldPolicy.from_proprio()
    p.reset("x")
    first = {"proprio": np.arange(13, dtype=np.float32)}
    assert p.act(first).tolist() == list(range(6, 13))
    assert p.act({"proprio": np.zeros(13, np.float32)}).tolist() == list(range(6, 13))
    p.reset()
    assert p.act({"proprio": np.zeros(13, np.float32)}).tolist() == [0.0] * 7


def write_record(folder, **changes):
    folder.mkdir()
    record = {
        "format": "lifd.model",
        "format_version": CHECKPOINT_FORMAT,
        "preset": "tiny",
        "action_dim": 7,
        "proprio_dim": 13,
        **changes,
    }
    (folder / CHECKPOINT_RECORD).write_text(json.dumps(record))
    return folder


def test_checkpoint_checks(tmp_path):
    with pytest.raises(ConfigError, match="no such checkpoint folder"):
        check_checkpoint(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="not a LIFD model folder"):
        check_checkpoint(tmp_path / "empty")
    ok = write_record(tmp_path / "ok")
    assert check_checkpoint(ok, preset="tiny")["preset"] == "tiny"
    with pytest.raises(CheckpointError, match=r"preset 'tiny', not the --preset 'base'"):
        check_checkpoint(ok, preset="base")
    with pytest.raises(CheckpointError, match="format version 99"):
        check_checkpoint(write_record(tmp_path / "v99", format_version=99))
    with pytest.raises(CheckpointError, match=r"action_dim = 4.*UR5e needs 7"):
        check_checkpoint(write_record(tmp_path / "mw", action_dim=4))
    bad = tmp_path / "garbled"
    bad.mkdir()
    (bad / CHECKPOINT_RECORD).write_text("{not json")
    with pytest.raises(CheckpointError, match="cannot be read"):
        check_checkpoint(bad)


def test_a_wrong_checkpoint_fails_before_the_camera_is_used(tmp_path):
    folder = write_record(tmp_path / "mw", action_dim=4)
    with pytest.raises(CheckpointError, match="action_dim"):
        build_policy(str(folder), simulated=True, task="OM")


def test_fit_image_crops_to_aspect_and_resizes():
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, 80:560] = 200  # the centre 480 x 480 square
    out = fit_image(img, (112, 112))
    assert out.shape == (112, 112, 3)
    assert out.dtype == np.uint8
    assert int(out.min()) == 200  # the dark side bands were cropped away
    assert fit_image(img, None) is img
    assert fit_image(img, (640, 480)) is img
