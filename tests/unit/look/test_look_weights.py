"""Loading VGGT checkpoints: both official formats, strict key checks, no pickled code, dtypes."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from lifd.config import preset
from lifd.errors import CheckpointError
from lifd.look.encoder import LookEncoder
from lifd.look.vggt import GeoVGGT
from lifd.look.weights import load_vggt, load_vggt_weights, read_state_dict

ART = Path(__file__).resolve().parents[2] / "artifacts" / "vggt"
WEIGHTS = ART / "tiny_reference_weights.safetensors"


@pytest.fixture(scope="module")
def state() -> dict[str, torch.Tensor]:
    return load_file(WEIGHTS)


@pytest.fixture(scope="module")
def ref() -> dict[str, torch.Tensor]:
    return load_file(ART / "tiny_reference_io.safetensors")


def _depth(model: GeoVGGT, ref) -> torch.Tensor:
    with torch.no_grad():
        out = model(ref["case1.images"].to(next(model.parameters()).dtype))
    return out.depth.float()


@pytest.mark.parametrize("fmt", ["safetensors", "pt", "wrapped-pt"])
def test_load_vggt_reproduces_reference_from_each_format(tmp_path, state, ref, fmt):
    path = tmp_path / ("model.safetensors" if fmt == "safetensors" else "model.pt")
    if fmt == "safetensors":
        save_file(state, path)
    else:
        torch.save({"model": state} if fmt == "wrapped-pt" else state, path)
    model = load_vggt(preset("tiny").encoder, path)
    assert not model.training
    assert not model.aggregator.patch_embed.mask_token.requires_grad
    assert model.aggregator.mean.device.type == "cpu"
    torch.testing.assert_close(_depth(model, ref), ref["case1.depth"], atol=2e-5, rtol=1e-4)


def test_bf16_option_halves_parameter_memory_and_stays_close(state, ref):
    model = load_vggt(preset("tiny").encoder, WEIGHTS, dtype=torch.bfloat16)
    assert {p.dtype for p in model.parameters()} == {torch.bfloat16}
    depth = _depth(model, ref)
    assert torch.isfinite(depth).all()
    # bf16 keeps ~3 significant digits; the depth map still agrees to a few percent.
    torch.testing.assert_close(depth, ref["case1.depth"], atol=0.0, rtol=5e-2)


def test_every_bad_key_is_listed(tmp_path, state):
    broken = dict(state)
    del broken["camera_head.embed_pose.bias"]
    broken["depth_head.extra.weight"] = torch.zeros(3)
    broken["point_head.norm.weight"] = torch.zeros(7)
    path = tmp_path / "broken.safetensors"
    save_file(broken, path)
    with pytest.raises(CheckpointError) as info:
        load_vggt(preset("tiny").encoder, path)
    msg = str(info.value)
    assert "1 missing: camera_head.embed_pose.bias" in msg
    assert "1 unexpected: depth_head.extra.weight" in msg
    assert "point_head.norm.weight [7] (model [128])" in msg


def test_ddp_prefix_gets_a_hint(tmp_path, state):
    path = tmp_path / "ddp.pt"
    torch.save({f"module.{k}": v for k, v in state.items()}, path)
    with pytest.raises(CheckpointError, match=r"strip 'module\.'"):
        load_vggt_weights(GeoVGGT(preset("tiny").encoder), path)


class _Payload:
    def __reduce__(self):
        return (print, ("pickled code ran",))


def test_pickled_code_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save({"weights": torch.zeros(1), "payload": _Payload()}, path)
    with pytest.raises(CheckpointError, match="refusing to unpickle"):
        read_state_dict(path)
    assert "pickled code ran" not in capsys.readouterr().out


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("model.ckpt", b"", "unknown format '.ckpt'"),
        ("model.safetensors", b"not a safetensors file", "cannot read safetensors"),
        ("model.pt", b"garbage", "cannot read checkpoint"),
    ],
)
def test_unreadable_files_raise_checkpoint_errors(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=match):
        read_state_dict(path)


def test_missing_file_and_non_tensor_content(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        read_state_dict(tmp_path / "nope.safetensors")
    path = tmp_path / "list.pt"
    torch.save([torch.zeros(1)], path)
    with pytest.raises(CheckpointError, match="not a mapping of names to tensors"):
        read_state_dict(path)


def test_official_weights_load_strictly_into_an_adapted_encoder(state, ref):
    encoder = LookEncoder(preset("tiny").encoder)
    assert encoder.lora is not None
    encoder.load_backbone(WEIGHTS)
    encoder.eval()
    # B = 0 at init: the adapted encoder computes exactly what VGGT does.
    with torch.no_grad():
        depth = encoder(ref["case1.images"]).depth
    torch.testing.assert_close(depth, ref["case1.depth"], atol=2e-5, rtol=1e-4)
