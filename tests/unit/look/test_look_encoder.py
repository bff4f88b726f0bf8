"""LookEncoder: Local Sense Tokens (one frame per image), LoRA wiring, what stage 1 trains."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lifd.config import preset
from lifd.errors import NonFiniteError, ShapeError
from lifd.look.encoder import LookEncoder

ART = Path(__file__).resolve().parents[2] / "artifacts" / "vggt"


@pytest.fixture(scope="module")
def encoder() -> LookEncoder:
    torch.manual_seed(0)
    enc = LookEncoder(preset("tiny").encoder)
    enc.load_backbone(ART / "tiny_reference_weights.safetensors")
    return enc.eval()


def test_encode_shapes_follow_the_config(encoder):
    cfg = encoder.config
    images = torch.rand(2, 3, cfg.image_size, cfg.image_size)
    with torch.no_grad():
        tokens = encoder.encode(images)
        views = encoder.encode(images[:, None].expand(-1, 3, -1, -1, -1))
    assert tokens.shape == (2, cfg.num_tokens, cfg.lst_dim)
    assert views.shape == (2, 3, cfg.num_tokens, cfg.lst_dim)
    torch.testing.assert_close(views[:, 1], tokens, atol=1e-5, rtol=1e-5)


def test_each_image_is_encoded_on_its_own(encoder):
    images = torch.rand(1, 3, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        together = encoder.encode(images)
        alone = torch.stack([encoder.encode(images[:, v]) for v in range(3)], dim=1)
    torch.testing.assert_close(together, alone, atol=1e-5, rtol=1e-5)


def test_lst_is_the_projected_final_patch_tokens(encoder):
    image = torch.rand(1, 3, 28, 42, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        layers = encoder.vggt.aggregator(image[:, None])
        expected = encoder.lst_proj(layers[-1][:, 0, 5:])
        tokens = encoder.encode(image)
    assert tokens.shape == (1, 6, encoder.config.lst_dim)
    torch.testing.assert_close(tokens, expected)


def test_adapters_change_the_tokens_once_trained(encoder):
    image = torch.rand(1, 3, 28, 28, generator=torch.Generator().manual_seed(3))
    plain = dataclasses.replace(encoder.config, lora_rank=0)
    base = LookEncoder(plain)
    base.load_state_dict(
        {k: v for k, v in encoder.state_dict().items() if not k.startswith("lora.")}
    )
    base.eval()
    with torch.no_grad():
        torch.testing.assert_close(base.encode(image), encoder.encode(image))
        assert encoder.lora is not None
        lora_b = next(p for n, p in encoder.lora.named_parameters() if n.endswith("lora_B"))
        lora_b.add_(0.5)
        try:
            assert not torch.allclose(base.encode(image), encoder.encode(image), atol=1e-4)
        finally:
            lora_b.sub_(0.5)


def test_adaptation_trains_adapters_and_heads_not_the_backbone():
    enc = LookEncoder(preset("tiny").encoder)
    trainable = {id(p) for p in enc.adaptation_parameters()}
    assert enc.lora is not None
    assert {id(p) for p in enc.lora.parameters()} <= trainable
    assert {id(p) for p in enc.vggt.depth_head.parameters()} <= trainable
    backbone = list(enc.vggt.aggregator.parameters())
    assert not any(p.requires_grad for p in backbone)
    assert not any(id(p) in trainable for p in backbone)
    # A loss on the depth head reaches the adapters (through the frozen backbone).
    lora_b = [p for n, p in enc.lora.named_parameters() if n.endswith("lora_B")]
    with torch.no_grad():
        for p in lora_b:
            p.normal_(std=0.01)
    enc.train()
    enc(torch.rand(1, 2, 3, 28, 28)).depth.mean().backward()
    assert all(p.grad is not None for p in lora_b)
    assert all(p.grad is None for p in backbone)


def test_without_adapters_the_backbone_trains_in_full():
    enc = LookEncoder(dataclasses.replace(preset("tiny").encoder, lora_rank=0))
    assert enc.lora is None
    list(enc.adaptation_parameters())
    assert enc.vggt.aggregator.frame_blocks[0].attn.qkv.weight.requires_grad
    assert not enc.vggt.aggregator.patch_embed.mask_token.requires_grad


def test_freeze_stops_every_gradient():
    enc = LookEncoder(preset("tiny").encoder)
    enc.freeze()
    assert not enc.training
    assert not any(p.requires_grad for p in enc.parameters())


def test_encode_only_model_has_no_heads():
    enc = LookEncoder(preset("tiny").encoder, heads=())
    assert enc.vggt.depth_head is None
    assert enc.encode(torch.rand(1, 3, 28, 28)).shape == (1, 4, 64)


@pytest.mark.parametrize(
    ("images", "error", "match"),
    [
        (torch.rand(28, 28), ShapeError, r"\(B, 3, H, W\)"),
        (torch.rand(1, 2, 2, 3, 28, 28), ShapeError, r"\(B, 3, H, W\)"),
        (torch.rand(1, 3, 28, 29), ShapeError, "multiples of the patch size"),
        (torch.full((1, 3, 28, 28), float("inf")), NonFiniteError, "NaN or inf"),
    ],
)
def test_bad_images_raise_clear_errors(encoder, images, error, match):
    with pytest.raises(error, match=match):
        encoder.encode(images)


def test_reference_weights_in_the_encoder_reproduce_reference_tokens(encoder):
    ref = load_file(ART / "tiny_reference_io.safetensors")
    with torch.no_grad():
        out = encoder(ref["case1.images"])
    torch.testing.assert_close(out.layers[-1], ref["case1.inter.aggregated_tokens.5"])
