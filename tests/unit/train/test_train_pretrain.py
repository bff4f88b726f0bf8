"""The geometry-pretraining recipe end to end, and its weights shipped and loaded by name."""

from __future__ import annotations

import json

import pytest

from lifd.cli.main import main
from lifd.config import preset
from lifd.look.encoder import LookEncoder
from lifd.look.metrics import GEOMETRY_METRICS
from lifd.look.registry import ENV_VAR
from lifd.train.pretrain import SCALES, ship_pretrained


@pytest.mark.slow
def test_the_smoke_recipe_writes_weights_and_a_full_report(tmp_path, monkeypatch):
    out = tmp_path / "pretrain"
    argv = ["train", "look", "--recipe", "pretrain", "--scale", "smoke", "--out", str(out)]
    assert main([*argv, "--quiet"]) == 0
    for name in ("encoder.safetensors", "backbone.safetensors", "report.json"):
        assert (out / name).is_file()
    report = json.loads((out / "report.json").read_text())
    suites = {"ur5e-OM", "ur5e-SA", "ur5e-HTR", "ur5e-LR", "procedural"}
    if "unavailable" not in report["data"].get("metaworld", {}):
        suites.add("metaworld")
    assert set(report["held_out"]) == suites
    for scores in report["held_out"].values():
        for when in ("before", "after"):
            assert set(scores[when]) == set(GEOMETRY_METRICS)
    assert report["recipe"]["scale"] == json.loads(json.dumps(vars(SCALES["smoke"])))
    assert report["recipe"]["trains"] == "backbone + heads"
    assert report["data_seeds"]["train"] == SCALES["smoke"].seed
    assert "commit" in report
    assert report["weights"]["bytes"] == (out / "backbone.safetensors").stat().st_size

    # Shipped into a registry folder, the weights load into the tiny preset by name.
    entry = ship_pretrained(out, "lifd-smoke-geo", tmp_path / "registry")
    assert entry.sha256 == report["weights"]["sha256"]
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "registry"))
    encoder = LookEncoder(preset("tiny").encoder)
    encoder.load_backbone("lifd-smoke-geo")
    assert encoder.origin["start"]["kind"] == "shipped"
    assert encoder.origin["start"]["commit"] == report["commit"]
