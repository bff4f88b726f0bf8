"""LoRA adapters: exact at init, hand-computed outputs, merge/unmerge, files, freezing."""

from __future__ import annotations

import json
import struct

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from lifd.errors import CheckpointError, ConfigError, InvalidInputError
from lifd.layers.lora import LoRA, LoRAConfig, read_lora_config

DIM = 8


class Attn(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.qkv = nn.Linear(DIM, 3 * DIM)
        self.proj = nn.Linear(DIM, DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        w = torch.softmax(q @ k.transpose(-1, -2) / DIM**0.5, dim=-1)
        return self.proj(w @ v)


class Mlp(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc1 = nn.Linear(DIM, 2 * DIM)
        self.fc2 = nn.Linear(2 * DIM, DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(torch.nn.functional.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(DIM)
        self.attn = Attn()
        self.mlp = Mlp()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm(x))
        return x + self.mlp(x)


class Aggregator(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.frame_blocks = nn.ModuleList([Block(), Block()])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.frame_blocks:
            x = block(x)
        return x


class Model(nn.Module):
    """A VGGT-shaped toy: adapters go in aggregator.*, the head has its own attn.qkv."""

    def __init__(self) -> None:
        super().__init__()
        self.aggregator = Aggregator()
        self.head = Block()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.aggregator(x))


def make(seed: int = 0) -> Model:
    torch.manual_seed(seed)
    return Model()


def config(**kw: object) -> LoRAConfig:
    args: dict[str, object] = {"rank": 2, "alpha": 4.0, "scope": "aggregator."}
    args.update(kw)
    return LoRAConfig(**args)  # type: ignore[arg-type]


def randomise_b(lora: LoRA, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name in lora.names:
            b = lora.adapter(name).lora_B
            b.copy_(torch.randn(b.shape, generator=g) * 0.3)


def test_matching_respects_scope_and_boundaries():
    model = make()
    lora = LoRA(model, config())
    assert lora.names == tuple(
        f"aggregator.frame_blocks.{i}.{m}"
        for i in range(2)
        for m in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
    )
    lora.remove()
    only = LoRA(model, config(targets=("mlp.fc2",), scope=""))
    assert only.names == (
        "aggregator.frame_blocks.0.mlp.fc2",
        "aggregator.frame_blocks.1.mlp.fc2",
        "head.mlp.fc2",
    )


def test_output_unchanged_at_init():
    model = make()
    x = torch.randn(3, 5, DIM)
    before = model(x)
    LoRA(model, config())
    torch.testing.assert_close(model(x), before, atol=0, rtol=0)


def test_hand_computation_of_one_layer():
    torch.manual_seed(0)
    layer = nn.Sequential(nn.Linear(DIM, 6))
    lora = LoRA(layer, LoRAConfig(rank=3, alpha=6.0, targets=("0",)))
    randomise_b(lora)
    a = lora.adapter("0").lora_A.detach()
    b = lora.adapter("0").lora_B.detach()
    w, bias = layer[0].weight.detach(), layer[0].bias.detach()
    x = torch.randn(4, DIM)
    expected = x @ w.T + bias + 2.0 * (x @ a.T) @ b.T
    assert lora.scale == 2.0
    torch.testing.assert_close(layer(x), expected, atol=1e-6, rtol=1e-6)


def test_merge_matches_hooks_and_unmerge_restores():
    model = make()
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    lora = LoRA(model, config())
    randomise_b(lora)
    x = torch.randn(2, 5, DIM)
    hooked = model(x)
    lora.merge()
    assert lora.merged
    torch.testing.assert_close(model(x), hooked, atol=1e-5, rtol=1e-5)
    changed = model.state_dict()["aggregator.frame_blocks.0.attn.qkv.weight"]
    assert not torch.allclose(changed, weights["aggregator.frame_blocks.0.attn.qkv.weight"])
    lora.merge()  # no-op when merged
    lora.unmerge()
    assert not lora.merged
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, weights[k], atol=1e-6, rtol=0)
    torch.testing.assert_close(model(x), hooked, atol=1e-5, rtol=1e-5)


def test_base_state_dict_keys_unchanged_and_strict_load():
    model = make()
    keys = list(model.state_dict())
    shapes = {k: v.shape for k, v in model.state_dict().items()}
    lora = LoRA(model, config())
    assert list(model.state_dict()) == keys
    assert {k: v.shape for k, v in model.state_dict().items()} == shapes
    # An "official checkpoint" of the base model still loads strictly.
    model.load_state_dict(make(seed=5).state_dict(), strict=True)
    # The adapters are not part of the base model, and the base model is not part of them.
    assert all(k.startswith("adapters.") for k in lora.state_dict())
    base = {id(p) for p in model.parameters()}
    assert not any(id(p) in base for p in lora.parameters())


def test_freezing_and_gradients_only_into_adapters():
    model = make()
    lora = LoRA(model, config())
    adapted = set(lora.names)
    for name, module in model.named_modules():
        if name in adapted:
            assert not module.weight.requires_grad
            assert not module.bias.requires_grad
    # Layers outside the scope keep training.
    assert model.head.attn.qkv.weight.requires_grad
    assert all(p.requires_grad for p in lora.parameters())
    randomise_b(lora)
    model.head.requires_grad_(False)
    for p in model.aggregator.parameters():
        if p.requires_grad:  # the LayerNorms are not adapted
            p.requires_grad_(False)
    model(torch.randn(2, 5, DIM)).square().sum().backward()
    assert all(p.grad is None for p in model.parameters())
    for name in lora.names:
        adapter = lora.adapter(name)
        assert adapter.lora_A.grad is not None
        assert adapter.lora_B.grad is not None
        assert adapter.lora_A.grad.abs().sum() > 0
        assert adapter.lora_B.grad.abs().sum() > 0


def test_gradient_of_b_at_init_is_nonzero():
    # With B = 0 only B gets a gradient at the first step (A's is zero): the usual LoRA start.
    model = make()
    lora = LoRA(model, config())
    model(torch.randn(2, 5, DIM)).sum().backward()
    adapter = lora.adapter(lora.names[0])
    assert adapter.lora_B.grad is not None
    assert adapter.lora_B.grad.abs().sum() > 0
    assert adapter.lora_A.grad is not None
    assert adapter.lora_A.grad.abs().sum() == 0


def test_remove_restores_base_behaviour():
    model = make()
    x = torch.randn(2, 5, DIM)
    before = model(x)
    lora = LoRA(model, config())
    randomise_b(lora)
    lora.merge()
    lora.remove()
    torch.testing.assert_close(model(x), before, atol=1e-5, rtol=1e-5)
    assert all(p.requires_grad for p in model.parameters())
    with pytest.raises(InvalidInputError, match="removed"):
        lora.merge()
    LoRA(model, config())  # can attach again after remove


def test_save_load_round_trip(tmp_path):
    model = make()
    lora = LoRA(model, config(dropout=0.1))
    randomise_b(lora)
    path = tmp_path / "lora.safetensors"
    lora.save(path)
    model.eval()
    x = torch.randn(2, 5, DIM)
    out = model(x)

    cfg = read_lora_config(path)
    assert cfg == config(dropout=0.1)
    other = make()
    other.eval()
    loaded = LoRA.from_file(other, path)
    for k, v in lora.adapter_state().items():
        torch.testing.assert_close(loaded.adapter_state()[k], v, atol=0, rtol=0)
    torch.testing.assert_close(other(x), out, atol=0, rtol=0)
    # Loading into existing adapters too.
    third = make()
    fresh = LoRA(third, config(dropout=0.1))
    fresh.load(path)
    third.eval()
    torch.testing.assert_close(third(x), out, atol=0, rtol=0)


def test_metadata(tmp_path):
    lora = LoRA(make(), config(targets=("attn.qkv", "mlp.fc2")))
    path = tmp_path / "a.safetensors"
    lora.save(path)
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        meta = json.loads(f.read(n))["__metadata__"]
    assert meta["rank"] == "2"
    assert float(meta["alpha"]) == 4.0
    assert json.loads(meta["targets"]) == ["attn.qkv", "mlp.fc2"]
    assert meta["scope"] == "aggregator."


def test_load_wrong_shapes_and_keys(tmp_path):
    lora = LoRA(make(), config())
    state = {k: v.clone() for k, v in lora.adapter_state().items()}
    meta = lora.metadata()
    bad = dict(state)
    bad["aggregator.frame_blocks.0.attn.qkv.lora_A"] = torch.zeros(3, DIM)
    del bad["aggregator.frame_blocks.1.mlp.fc1.lora_B"]
    bad["aggregator.extra.lora_A"] = torch.zeros(2, 2)
    path = tmp_path / "bad.safetensors"
    save_file(bad, str(path), metadata=meta)
    with pytest.raises(CheckpointError) as info:
        lora.load(path)
    msg = str(info.value)
    assert "mis-shaped keys: aggregator.frame_blocks.0.attn.qkv.lora_A (file [3, 8]" in msg
    assert "missing keys: aggregator.frame_blocks.1.mlp.fc1.lora_B" in msg
    assert "unexpected keys: aggregator.extra.lora_A" in msg
    # The adapters were left untouched.
    for k, v in lora.adapter_state().items():
        torch.testing.assert_close(v, state[k], atol=0, rtol=0)


def test_load_rejects_other_files_and_alpha(tmp_path):
    lora = LoRA(make(), config())
    plain = tmp_path / "plain.safetensors"
    save_file(dict(lora.adapter_state()), str(plain))
    with pytest.raises(CheckpointError, match="not a lifd LoRA file"):
        lora.load(plain)
    other_alpha = tmp_path / "alpha.safetensors"
    meta = {**lora.metadata(), "alpha": "8.0"}
    save_file(dict(lora.adapter_state()), str(other_alpha), metadata=meta)
    with pytest.raises(CheckpointError, match="alpha"):
        lora.load(other_alpha)
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"abc")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        lora.load(junk)


def test_load_while_merged_is_refused(tmp_path):
    lora = LoRA(make(), config())
    path = tmp_path / "a.safetensors"
    lora.save(path)
    lora.merge()
    with pytest.raises(InvalidInputError, match="unmerge"):
        lora.load(path)


def test_config_errors():
    with pytest.raises(ConfigError, match="rank"):
        LoRAConfig(rank=0, alpha=1.0)
    with pytest.raises(ConfigError, match="rank"):
        LoRAConfig(rank=-2, alpha=1.0)
    with pytest.raises(ConfigError, match="alpha"):
        LoRAConfig(rank=2, alpha=0.0)
    with pytest.raises(ConfigError, match="dropout"):
        LoRAConfig(rank=2, alpha=1.0, dropout=1.0)
    with pytest.raises(ConfigError, match="targets"):
        LoRAConfig(rank=2, alpha=1.0, targets=())
    assert LoRAConfig(rank=2, alpha=1.0, targets="mlp.fc1").targets == ("mlp.fc1",)  # type: ignore[arg-type]


def test_no_match_names_targets():
    model = make()
    with pytest.raises(ConfigError, match=r"\['attn\.qkvv'\].*aggregator\."):
        LoRA(model, config(targets=("attn.qkvv", "mlp.fc1")))
    with pytest.raises(ConfigError, match=r"mlp\.fc1"):
        LoRA(model, config(targets=("mlp.fc1",), scope="decoder."))
    # Nothing was attached by the failed constructions.
    LoRA(model, config())


def test_attach_twice_is_an_error():
    model = make()
    LoRA(model, config(targets=("mlp.fc1",)))
    with pytest.raises(InvalidInputError, match="already carries"):
        LoRA(model, config(targets=("mlp.fc1", "mlp.fc2")))
    LoRA(model, config(targets=("mlp.fc2",)))  # other layers are fine


def test_dropout_only_in_training_mode():
    torch.manual_seed(0)
    layer = nn.Sequential(nn.Linear(DIM, DIM))
    lora = LoRA(layer, LoRAConfig(rank=2, alpha=2.0, targets=("0",), dropout=0.5))
    randomise_b(lora)
    x = torch.randn(64, DIM)
    layer.eval()
    torch.testing.assert_close(layer(x), layer(x), atol=0, rtol=0)
    layer.train()
    assert not torch.allclose(layer(x), layer(x))


def test_dtypes_follow_the_input():
    torch.manual_seed(0)
    layer = nn.Sequential(nn.Linear(DIM, DIM)).to(torch.float64)
    lora = LoRA(layer, LoRAConfig(rank=2, alpha=2.0, targets=("0",)))
    assert lora.adapter("0").lora_A.dtype == torch.float64
    half = nn.Sequential(nn.Linear(DIM, DIM)).to(torch.bfloat16)
    hl = LoRA(half, LoRAConfig(rank=2, alpha=2.0, targets=("0",)))
    assert hl.adapter("0").lora_A.dtype == torch.float32
    randomise_b(hl)
    x = torch.randn(3, DIM, dtype=torch.bfloat16)
    y = half(x)
    assert y.dtype == torch.bfloat16
    a = hl.adapter("0").lora_A.detach().to(torch.bfloat16)
    b = hl.adapter("0").lora_B.detach().to(torch.bfloat16)
    base = torch.nn.functional.linear(x, half[0].weight, half[0].bias)
    torch.testing.assert_close(y, base + (x @ a.T) @ b.T, atol=2e-2, rtol=2e-2)
    hl.merge()
    torch.testing.assert_close(half(x), y, atol=5e-2, rtol=5e-2)
