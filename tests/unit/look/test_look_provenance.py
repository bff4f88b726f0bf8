"""Encoder records: starting weights and adaptation, from stage 1 to the model folder."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from safetensors.torch import save_file

from lifd.config import apply_overrides, preset
from lifd.demo import _encoder_note
from lifd.look.encoder import LookEncoder
from lifd.look.provenance import encoder_record, sha256_file, stage1_record, starting_weights
from lifd.model import CHECKPOINT_RECORD, LifdModel
from lifd.train.fixture import SMALL_OVERRIDES
from lifd.train.parts import frozen_encoder


@pytest.fixture(scope="module")
def cfg():
    return apply_overrides(preset("tiny"), list(SMALL_OVERRIDES))


def test_starting_weights_name_random_init_or_a_file_and_its_hash(tmp_path):
    assert starting_weights("") == {"kind": "random init"}
    f = tmp_path / "w.bin"
    f.write_bytes(b"abc" * 1000)
    digest = hashlib.sha256(b"abc" * 1000).hexdigest()
    assert sha256_file(f) == digest
    assert starting_weights(str(f)) == {"kind": "file", "path": str(f), "sha256": digest}
    assert starting_weights(str(tmp_path / "none"))["sha256"] is None
    assert encoder_record("") == {"start": {"kind": "random init"}, "adaptation": None}


def test_a_stage_1_file_carries_its_runs_record_into_the_model_folder(tmp_path, cfg):
    run = tmp_path / "look"
    run.mkdir()
    torch.manual_seed(0)
    save_file(LookEncoder(cfg.encoder).state_dict(), run / "encoder.safetensors")
    adaptation = {"stage": "look", "steps": 3, "trains": "lora + heads", "data": []}
    report = {"encoder": encoder_record("", adaptation)}
    (run / "report.json").write_text(json.dumps(report))
    record = stage1_record(run / "encoder.safetensors")
    assert record["start"] == {"kind": "random init"}
    assert record["adaptation"] == adaptation
    assert record["sha256"] == sha256_file(run / "encoder.safetensors")

    model = LifdModel(cfg)
    assert model.encoder_origin == encoder_record("")
    model.load_encoder(run / "encoder.safetensors")
    assert model.encoder_origin == record
    folder = model.save(tmp_path / "model")
    assert json.loads((folder / CHECKPOINT_RECORD).read_text())["encoder"] == record
    assert LifdModel.load(folder).encoder_origin == record
    # The frozen encoder of the later stages carries the same record.
    assert frozen_encoder(cfg, run / "encoder.safetensors").origin == record
    # Without a report beside the file, what is not known says so.
    (run / "report.json").unlink()
    bare = stage1_record(run / "encoder.safetensors")
    assert (bare["start"], bare["adaptation"]) == ("unknown", "unknown")


def test_the_demo_report_says_what_the_encoder_started_from():
    record = encoder_record(
        "",
        {
            "stage": "look",
            "steps": 4,
            "trains": "lora + heads",
            "data": [{"source": "procedural", "weight": 1.0}],
        },
    )
    note = _encoder_note(record)
    assert "random init (no geometry-pretrained weights)" in note
    assert "4 steps on procedural (weight 1.0)" in note
    assert "not recorded" in _encoder_note(None)
